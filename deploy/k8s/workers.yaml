# One worker Deployment per queue, sized for its stage; KEDA (autoscaling.yaml) scales each
# on its own queue's depth. A stopped pod finishes its task (warm shutdown) within the grace
# period; a task cut off later is re-sent by the reconciler when its lease expires.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-worker-ingest
  labels: {app: megovista, role: worker, queue: ingest}
spec:
  replicas: 1
  selector:
    matchLabels: {app: megovista, role: worker, queue: ingest}
  template:
    metadata:
      labels: {app: megovista, role: worker, queue: ingest}
    spec:
      terminationGracePeriodSeconds: 600
      containers:
        - name: worker
          image: megovista
          args: ["worker", "-Q", "ingest", "--concurrency", "1"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: "1", memory: 2Gi, ephemeral-storage: 20Gi}
            limits: {memory: 4Gi, ephemeral-storage: 100Gi}
          volumeMounts: [{name: work, mountPath: /var/lib/megovista/work}]
      volumes:
        - name: work
          emptyDir: {}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-worker-head
  labels: {app: megovista, role: worker, queue: head}
spec:
  replicas: 1
  selector:
    matchLabels: {app: megovista, role: worker, queue: head}
  template:
    metadata:
      labels: {app: megovista, role: worker, queue: head}
    spec:
      terminationGracePeriodSeconds: 3600
      containers:
        - name: worker
          image: megovista
          args: ["worker", "-Q", "head", "--concurrency", "1"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: "4", memory: 8Gi, ephemeral-storage: 20Gi}
            limits: {memory: 16Gi, ephemeral-storage: 100Gi}
          volumeMounts: [{name: work, mountPath: /var/lib/megovista/work}]
      volumes:
        - name: work
          emptyDir: {}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-worker-detect
  labels: {app: megovista, role: worker, queue: detect}
spec:
  replicas: 1
  selector:
    matchLabels: {app: megovista, role: worker, queue: detect}
  template:
    metadata:
      labels: {app: megovista, role: worker, queue: detect}
    spec:
      terminationGracePeriodSeconds: 1800
      containers:
        - name: worker
          image: megovista
          args: ["worker", "-Q", "detect", "--concurrency", "1"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: "2", memory: 4Gi, ephemeral-storage: 20Gi}
            limits: {memory: 8Gi, ephemeral-storage: 100Gi}
          volumeMounts: [{name: work, mountPath: /var/lib/megovista/work}]
      volumes:
        - name: work
          emptyDir: {}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-worker-depth
  labels: {app: megovista, role: worker, queue: depth}
spec:
  replicas: 1
  selector:
    matchLabels: {app: megovista, role: worker, queue: depth}
  template:
    metadata:
      labels: {app: megovista, role: worker, queue: depth}
    spec:
      terminationGracePeriodSeconds: 1800
      containers:
        - name: worker
          image: megovista
          args: ["worker", "-Q", "depth", "--concurrency", "1"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: "4", memory: 8Gi, ephemeral-storage: 20Gi}
            limits: {memory: 16Gi, ephemeral-storage: 100Gi}
          volumeMounts: [{name: work, mountPath: /var/lib/megovista/work}]
      volumes:
        - name: work
          emptyDir: {}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-worker-mano
  labels: {app: megovista, role: worker, queue: mano}
spec:
  replicas: 1
  selector:
    matchLabels: {app: megovista, role: worker, queue: mano}
  template:
    metadata:
      labels: {app: megovista, role: worker, queue: mano}
    spec:
      terminationGracePeriodSeconds: 1800
      containers:
        - name: worker
          image: megovista
          args: ["worker", "-Q", "mano", "--concurrency", "1"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: "4", memory: 8Gi, ephemeral-storage: 20Gi}
            limits: {memory: 16Gi, ephemeral-storage: 100Gi}
          volumeMounts: [{name: work, mountPath: /var/lib/megovista/work}]
      volumes:
        - name: work
          emptyDir: {}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-worker-qc
  labels: {app: megovista, role: worker, queue: qc}
spec:
  replicas: 1
  selector:
    matchLabels: {app: megovista, role: worker, queue: qc}
  template:
    metadata:
      labels: {app: megovista, role: worker, queue: qc}
    spec:
      terminationGracePeriodSeconds: 600
      containers:
        - name: worker
          image: megovista
          args: ["worker", "-Q", "qc", "--concurrency", "1"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: "1", memory: 2Gi, ephemeral-storage: 20Gi}
            limits: {memory: 4Gi, ephemeral-storage: 100Gi}
          volumeMounts: [{name: work, mountPath: /var/lib/megovista/work}]
      volumes:
        - name: work
          emptyDir: {}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: megovista-worker-control
  labels: {app: megovista, role: worker, queue: control}
spec:
  replicas: 1
  selector:
    matchLabels: {app: megovista, role: worker, queue: control}
  template:
    metadata:
      labels: {app: megovista, role: worker, queue: control}
    spec:
      terminationGracePeriodSeconds: 60
      containers:
        - name: worker
          image: megovista
          args: ["worker", "-Q", "control", "--concurrency", "1"]
          envFrom:
            - configMapRef: {name: megovista-config}
            - secretRef: {name: megovista-secrets}
          resources:
            requests: {cpu: "250m", memory: 512Mi, ephemeral-storage: 20Gi}
            limits: {memory: 1Gi, ephemeral-storage: 100Gi}
          volumeMounts: [{name: work, mountPath: /var/lib/megovista/work}]
      volumes:
        - name: work
          emptyDir: {}
