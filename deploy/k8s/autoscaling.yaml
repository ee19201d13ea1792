# KEDA ScaledObjects: each worker Deployment follows the length of its Redis list
# (<MEGOVISTA_REDIS_KEY_PREFIX><queue>); one replica per `listLength` waiting messages.
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: megovista-worker-ingest
spec:
  scaleTargetRef: {name: megovista-worker-ingest}
  minReplicaCount: 1
  maxReplicaCount: 8
  cooldownPeriod: 600
  triggers:
    - type: redis
      metadata:
        address: redis.megovista.svc:6379
        databaseIndex: "0"
        listName: "megovista:ingest"
        listLength: "2"
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: megovista-worker-head
spec:
  scaleTargetRef: {name: megovista-worker-head}
  minReplicaCount: 0
  maxReplicaCount: 16
  cooldownPeriod: 600
  triggers:
    - type: redis
      metadata:
        address: redis.megovista.svc:6379
        databaseIndex: "0"
        listName: "megovista:head"
        listLength: "2"
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: megovista-worker-detect
spec:
  scaleTargetRef: {name: megovista-worker-detect}
  minReplicaCount: 0
  maxReplicaCount: 8
  cooldownPeriod: 600
  triggers:
    - type: redis
      metadata:
        address: redis.megovista.svc:6379
        databaseIndex: "0"
        listName: "megovista:detect"
        listLength: "2"
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: megovista-worker-depth
spec:
  scaleTargetRef: {name: megovista-worker-depth}
  minReplicaCount: 0
  maxReplicaCount: 8
  cooldownPeriod: 600
  triggers:
    - type: redis
      metadata:
        address: redis.megovista.svc:6379
        databaseIndex: "0"
        listName: "megovista:depth"
        listLength: "2"
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: megovista-worker-mano
spec:
  scaleTargetRef: {name: megovista-worker-mano}
  minReplicaCount: 0
  maxReplicaCount: 8
  cooldownPeriod: 600
  triggers:
    - type: redis
      metadata:
        address: redis.megovista.svc:6379
        databaseIndex: "0"
        listName: "megovista:mano"
        listLength: "2"
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: megovista-worker-qc
spec:
  scaleTargetRef: {name: megovista-worker-qc}
  minReplicaCount: 1
  maxReplicaCount: 4
  cooldownPeriod: 600
  triggers:
    - type: redis
      metadata:
        address: redis.megovista.svc:6379
        databaseIndex: "0"
        listName: "megovista:qc"
        listLength: "2"
