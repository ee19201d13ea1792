apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-api
  labels: {app: megovista, role: api}
spec:
  replicas: 2
  selector:
    matchLabels: {app: megovista, role: api}
  template:
    metadata:
      labels: {app: megovista, role: api}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      containers:
        - name: api
          image: megovista
          args: ["serve", "--host", "0.0.0.0", "--port", "8000"]
          ports: [{containerPort: 8000, name: http}]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 10
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 20
          resources:
            # commit assembles and validates a recording: CPU for decoding, disk for the file
            requests: {cpu: "1", memory: 2Gi, ephemeral-storage: 40Gi}
            limits: {memory: 4Gi, ephemeral-storage: 220Gi}
          volumeMounts: [{name: work, mountPath: /var/lib/megovista/work}]
      volumes:
        - name: work
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: megovista-api
spec:
  selector: {app: megovista, role: api}
  ports:
    - name: http
      port: 80
      targetPort: http
