# Settings shared by every process (services/settings.py: MEGOVISTA_<FIELD>).
apiVersion: v1
kind: ConfigMap
metadata:
  name: megovista-config
data:
  MEGOVISTA_STORE_URL: "s3://megovista-prod"
  MEGOVISTA_S3_ENDPOINT_URL: "http://minio.storage.svc:9000"   # remove for AWS S3
  MEGOVISTA_S3_REGION: "us-east-1"
  MEGOVISTA_BROKER_URL: "redis://redis.megovista.svc:6379/0"
  MEGOVISTA_REDIS_KEY_PREFIX: "megovista:"
  MEGOVISTA_LEASE_TTL_S: "120"
  MEGOVISTA_HEARTBEAT_S: "15"
  MEGOVISTA_RECONCILE_INTERVAL_S: "30"
  MEGOVISTA_RESEND_AFTER_S: "1800"
  MEGOVISTA_VISIBILITY_TIMEOUT_S: "21600"   # above the longest stage (6 h)
  MEGOVISTA_MAX_ATTEMPTS: "5"
