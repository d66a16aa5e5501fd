# The bore service: PostgreSQL (Dagster's instance storage + the run catalog), MinIO (the store's
# Parquet files and Dagster's intermediate results), Redis (the Celery broker and result backend), the
# project's code location (gRPC; the distributed one: every step a Celery task), the Dagster webserver
# and daemon (runs launched in the code container orchestrate; steps go to the workers), and the
# Celery workers, as many as wanted:
#   docker compose up -d --build --scale worker=4    then http://localhost:3000 (Dagster UI), :9001 (MinIO)
# Drop complete runs (folders with DONE) into ./inbox; the inbox sensor ingests them.
# Checked by tests/test_deploy.py (against the Compose specification with check-jsonschema, and the
# services against the code) and tests/test_distributed.py (the worker command on loopback); no
# container engine runs where the tests run.
name: bore

x-bore-env: &bore-env
  DAGSTER_HOME: /opt/dagster/home
  DAGSTER_PG_USER: bore
  DAGSTER_PG_PASSWORD: bore-secret
  DAGSTER_PG_HOST: postgres
  DAGSTER_PG_PORT: "5432"
  DAGSTER_PG_DB: dagster
  BORE_STORE: s3://bore-store/fleet
  BORE_S3_ENDPOINT: http://minio:9000
  BORE_INBOX: /inbox
  BORE_CATALOG_URL: postgresql+psycopg://bore:bore-secret@postgres:5432/bore_catalog
  BORE_CELERY_BROKER: redis://redis:6379/0
  BORE_CELERY_BACKEND: redis://redis:6379/1
  BORE_DAGSTER_IO: s3://bore-dagster/io
  AWS_ACCESS_KEY_ID: bore-minio
  AWS_SECRET_ACCESS_KEY: bore-minio-secret
  AWS_REGION: us-east-1

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: bore
      POSTGRES_PASSWORD: bore-secret
      POSTGRES_DB: dagster
    volumes:
      - pgdata:/var/lib/postgresql/data
      - ./deploy/postgres-init.sql:/docker-entrypoint-initdb.d/10-bore-catalog.sql:ro
    ports:
      - "5432:5432"
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U bore -d dagster"]
      interval: 5s
      timeout: 5s
      retries: 20

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--address", ":9000", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: bore-minio
      MINIO_ROOT_PASSWORD: bore-minio-secret
    volumes:
      - miniodata:/data
    ports:
      - "9000:9000"
      - "9001:9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20

  redis:
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    expose:
      - "6379"
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 20

  # once, before any run: the store writer's pool (stored_run, pool "bore_store") takes one step at a
  # time. Set explicitly: left to dagster.yaml's default_limit, runs starting together race to create
  # the pool on first use and all but one fail (dagster 1.13.27 on PostgreSQL)
  pools:
    image: bore-health:latest
    command: ["dagster", "instance", "concurrency", "set", "bore_store", "1"]
    environment: *bore-env
    restart: "no"
    depends_on:
      postgres: {condition: service_healthy}

  code:
    build: .
    image: bore-health:latest
    command: ["dagster", "code-server", "start", "-h", "0.0.0.0", "-p", "4000", "-m", "pipelines.dagster.celery_definitions"]
    environment: *bore-env
    volumes:
      - ./inbox:/inbox
    expose:
      - "4000"
    depends_on:
      postgres: {condition: service_healthy}
      minio: {condition: service_healthy}
      redis: {condition: service_healthy}
      pools: {condition: service_completed_successfully}

  webserver:
    image: bore-health:latest
    command: ["dagster-webserver", "-h", "0.0.0.0", "-p", "3000", "-w", "/opt/dagster/app/workspace.yaml"]
    environment: *bore-env
    ports:
      - "3000:3000"
    depends_on:
      postgres: {condition: service_healthy}
      code: {condition: service_started}

  daemon:
    image: bore-health:latest
    command: ["dagster-daemon", "run", "-w", "/opt/dagster/app/workspace.yaml"]
    environment: *bore-env
    volumes:
      - ./inbox:/inbox
    depends_on:
      postgres: {condition: service_healthy}
      code: {condition: service_started}

  # the steps of every run: `docker compose up --scale worker=N`; no container_name and no published
  # ports, so any number of them can run; each takes as many steps at once as it has cores
  worker:
    image: bore-health:latest
    command: ["dagster-celery", "worker", "start", "-A", "pipelines.dagster.celery_app", "-l", "WARNING"]
    environment: *bore-env
    volumes:
      - ./inbox:/inbox
    stop_grace_period: 2m   # a warm shutdown lets the running steps finish
    depends_on:
      postgres: {condition: service_healthy}
      minio: {condition: service_healthy}
      redis: {condition: service_healthy}
      pools: {condition: service_completed_successfully}
      code: {condition: service_started}

volumes:
  pgdata:
  miniodata:
  redisdata:
