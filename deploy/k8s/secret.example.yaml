# Replace with real values (or an ExternalSecret); never commit real credentials.
apiVersion: v1
kind: Secret
metadata:
  name: megovista-secrets
type: Opaque
stringData:
  MEGOVISTA_DATABASE_URL: "postgresql+psycopg://megovista:CHANGE-ME@postgres.megovista.svc:5432/megovista"
  MEGOVISTA_S3_ACCESS_KEY: "CHANGE-ME"
  MEGOVISTA_S3_SECRET_KEY: "CHANGE-ME"
