# The scaled-out service: Redis (queue only), PostgreSQL (the source of truth), MinIO
# (S3-compatible artifacts), the API, and workers.
#   CASRL_API_KEYS=change-me docker compose up --scale worker=4
# Every service reads the same settings from x-casrl-env.
x-casrl-env: &casrl-env
  REDIS_URL: redis://redis:6379/0
  DATABASE_URL: postgresql+psycopg://casrl:casrl@postgres:5432/casrl
  ARTIFACT_URL: s3://casrl-artifacts/artifacts
  CASRL_ARTIFACT_OPTIONS: '{"endpoint_url": "http://minio:9000"}'
  AWS_ACCESS_KEY_ID: casrl
  AWS_SECRET_ACCESS_KEY: casrl-secret
  AWS_DEFAULT_REGION: us-east-1
  CASRL_API_KEYS: "${CASRL_API_KEYS:?set CASRL_API_KEYS, the API is exposed beyond localhost}"
  CASRL_MAX_ATTEMPTS: "3"
  CASRL_HEARTBEAT_S: "5"
  CASRL_REAPER_TIMEOUT_S: "30"
  OMP_NUM_THREADS: "1"

services:
  redis:
    image: redis:7.2-alpine
    command: ["redis-server", "--appendonly", "yes"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 10
    volumes:
      - redis-data:/data

  postgres:
    image: postgres:16-alpine
    environment:
      POSTGRES_USER: casrl
      POSTGRES_PASSWORD: casrl
      POSTGRES_DB: casrl
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U casrl -d casrl"]
      interval: 5s
      retries: 10
    volumes:
      - postgres-data:/var/lib/postgresql/data

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: casrl
      MINIO_ROOT_PASSWORD: casrl-secret
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      retries: 10
    volumes:
      - minio-data:/data

  minio-init:
    image: minio/mc:latest
    depends_on:
      minio:
        condition: service_healthy
    entrypoint: ["/bin/sh", "-c", "mc alias set local http://minio:9000 casrl casrl-secret && mc mb --ignore-existing local/casrl-artifacts"]

  api:
    build: .
    image: casrl:latest
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    environment: *casrl-env
    ports:
      - "8000:8000"
    depends_on:
      redis:
        condition: service_healthy
      postgres:
        condition: service_healthy
      minio-init:
        condition: service_completed_successfully

  worker:
    image: casrl:latest
    command: ["worker", "--queues", "cpu"]
    environment: *casrl-env
    # SIGTERM checkpoints the running job and requeues it; give it time to do so
    stop_signal: SIGTERM
    stop_grace_period: 60s
    depends_on:
      api:
        condition: service_started
    deploy:
      replicas: 1

volumes:
  redis-data:
  postgres-data:
  minio-data:
