# The foodvol stack: PostgreSQL (captures, results and the job queue), MinIO (S3-compatible blob
# store), a one-shot migration, the API (several uvicorn processes) and workers. docs/SCALE.md
# explains it; CI has no Docker engine and checks this file instead (tests/test_compose.py).
#   docker compose up -d --scale worker=4     then  http://127.0.0.1:8000/docs
#   docker compose exec api foodvol token create --role admin
x-foodvol-env: &foodvol-env
  FOODVOL_DATABASE_URL: postgresql+psycopg://foodvol:foodvol@postgres:5432/foodvol
  FOODVOL_DATA_DIR: /data
  FOODVOL_MODEL_PATH: /app/models/foodseg.onnx
  FOODVOL_JOB_QUEUE: "true"
  FOODVOL_JOB_MAX_ATTEMPTS: "5"
  FOODVOL_WORKER_HEARTBEAT_S: "5"
  FOODVOL_WORKER_STALLED_S: "30"
  FOODVOL_BLOB_BACKEND: s3
  FOODVOL_S3_BUCKET: foodvol
  FOODVOL_S3_ENDPOINT_URL: http://minio:9000
  FOODVOL_S3_ACCESS_KEY_ID: foodvol
  FOODVOL_S3_SECRET_ACCESS_KEY: foodvol-secret

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_DB: foodvol
      POSTGRES_USER: foodvol
      POSTGRES_PASSWORD: foodvol
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U foodvol -d foodvol"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: foodvol
      MINIO_ROOT_PASSWORD: foodvol-secret
    volumes:
      - blobs:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  # The bucket, once (MinIO's own client).
  bucket:
    image: minio/mc:RELEASE.2025-04-16T18-13-26Z
    entrypoint: ["sh", "-c", "mc alias set local http://minio:9000 foodvol foodvol-secret && mc mb --ignore-existing local/foodvol"]
    depends_on:
      minio:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "true"]
    restart: "no"

  # Schema and nutrient table, once, before any replica starts.
  migrate:
    build: .
    image: foodvol:latest
    command: ["foodvol", "migrate"]
    environment: *foodvol-env
    depends_on:
      postgres:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "true"]
    restart: "no"

  api:
    build: .
    image: foodvol:latest
    command: ["foodvol", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "4"]
    environment: *foodvol-env
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      migrate:
        condition: service_completed_successfully
      bucket:
        condition: service_completed_successfully
      minio:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/v1/health"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  # docker compose up --scale worker=N: each runs one job at a time (the pipeline is CPU-bound).
  worker:
    build: .
    image: foodvol:latest
    command: ["foodvol", "worker", "--concurrency", "1", "--alive-file", "/tmp/foodvol-worker-alive"]
    environment: *foodvol-env
    depends_on:
      migrate:
        condition: service_completed_successfully
      bucket:
        condition: service_completed_successfully
      minio:
        condition: service_healthy
    healthcheck:
      # Touched after every round of stalled-job recovery, which needs the database.
      test: ["CMD-SHELL", "test $$(( $$(date +%s) - $$(stat -c %Y /tmp/foodvol-worker-alive) )) -lt 60"]
      interval: 10s
      timeout: 5s
      retries: 3
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  pgdata:
  blobs:
