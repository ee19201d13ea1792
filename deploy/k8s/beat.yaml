# Exactly one beat: it sends the reconciler (re-sends lost or stale work) to the control queue.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-beat
  labels: {app: megovista, role: beat}
spec:
  replicas: 1
  strategy: {type: Recreate}
  selector:
    matchLabels: {app: megovista, role: beat}
  template:
    metadata:
      labels: {app: megovista, role: beat}
    spec:
      containers:
        - name: beat
          image: megovista
          args: ["beat", "--schedule", "/tmp/beat-schedule"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: 50m, memory: 256Mi}
            limits: {memory: 512Mi}
