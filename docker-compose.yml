# The whole fleet on one host: `docker compose up --build`, then create a key:
#   docker compose run --rm api apikey create --project demo --scopes upload,read,review
# and upload to http://localhost:8000 (OpenAPI at /openapi.json, dashboard at /dashboard).
# Scale one stage's fleet on its own: `docker compose up -d --scale worker-head=4`.
x-megovista: &megovista
  build: {context: ., dockerfile: deploy/Dockerfile}
  image: megovista:0.1.0
  restart: unless-stopped
  environment: &env
    MEGOVISTA_DATABASE_URL: postgresql+psycopg://megovista:megovista@postgres:5432/megovista
    MEGOVISTA_STORE_URL: s3://megovista
    MEGOVISTA_S3_ENDPOINT_URL: http://minio:9000
    MEGOVISTA_S3_ACCESS_KEY: megovista
    MEGOVISTA_S3_SECRET_KEY: megovista-secret
    MEGOVISTA_BROKER_URL: redis://redis:6379/0
    MEGOVISTA_REDIS_KEY_PREFIX: "megovista:"
    MEGOVISTA_VISIBILITY_TIMEOUT_S: "21600"
  depends_on: &deps
    migrate: {condition: service_completed_successfully}
    redis: {condition: service_healthy}
    bucket: {condition: service_completed_successfully}

services:
  postgres:
    image: postgres:15
    environment: {POSTGRES_USER: megovista, POSTGRES_PASSWORD: megovista, POSTGRES_DB: megovista}
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck: {test: ["CMD", "pg_isready", "-U", "megovista"], interval: 5s, retries: 20}

  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
    volumes: [redisdata:/data]
    healthcheck: {test: ["CMD", "redis-cli", "ping"], interval: 5s, retries: 20}

  minio:  # the S3 server (any S3-compatible one works: AWS, SeaweedFS, ...)
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment: {MINIO_ROOT_USER: megovista, MINIO_ROOT_PASSWORD: megovista-secret}
    volumes: [s3data:/data]
    ports: ["9001:9001"]
    healthcheck: {test: ["CMD", "mc", "ready", "local"], interval: 5s, retries: 20}

  bucket:  # one-shot: create the bucket
    image: minio/mc:latest
    depends_on: {minio: {condition: service_healthy}}
    entrypoint: ["/bin/sh", "-c", "mc alias set s3 http://minio:9000 megovista megovista-secret && mc mb -p s3/megovista"]
    restart: "no"

  migrate:  # one-shot: the Alembic migrations
    <<: *megovista
    command: ["db", "upgrade"]
    restart: "no"
    depends_on: {postgres: {condition: service_healthy}}

  api:
    <<: *megovista
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports: ["8000:8000"]
    healthcheck: {test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://localhost:8000/readyz')"], interval: 10s}

  # One worker service per queue (scale each with --scale).
  worker-ingest:
    <<: *megovista
    command: ["worker", "-Q", "ingest"]
  worker-head:
    <<: *megovista
    command: ["worker", "-Q", "head"]
  worker-detect:
    <<: *megovista
    command: ["worker", "-Q", "detect"]
  worker-depth:
    <<: *megovista
    command: ["worker", "-Q", "depth"]
  worker-mano:
    <<: *megovista
    command: ["worker", "-Q", "mano"]
  worker-qc:
    <<: *megovista
    command: ["worker", "-Q", "qc"]
  worker-control:  # reconciler passes and webhooks
    <<: *megovista
    command: ["worker", "-Q", "control"]

  beat:  # exactly one: sends the reconciler every 30 s
    <<: *megovista
    command: ["beat", "--schedule", "/tmp/beat-schedule"]

volumes:
  pgdata:
  redisdata:
  s3data:
