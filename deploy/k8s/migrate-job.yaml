# One-shot schema migration; run before rolling out a new api/worker version.
apiVersion: batch/v1
kind: Job
metadata:
  name: megovista-migrate
spec:
  backoffLimit: 3
  ttlSecondsAfterFinished: 86400
  template:
    spec:
      restartPolicy: OnFailure
      containers:
        - name: migrate
          image: megovista
          args: ["db", "upgrade"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: 100m, memory: 256Mi}
            limits: {memory: 512Mi}
