# The bore service on one host: PostgreSQL (Dagster's instance storage + the run catalog), MinIO (the
# store's Parquet files), the project's code location (gRPC), the Dagster webserver and daemon.
#   docker compose up -d --build      then open http://localhost:3000 (Dagster UI), http://localhost:9001 (MinIO)
# Drop complete runs (folders with DONE) into ./inbox; the inbox sensor ingests them.
# Checked by tests/test_deploy.py (no container engine runs where the tests run).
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

  code:
    build: .
    image: bore-health:latest
    command: ["dagster", "code-server", "start", "-h", "0.0.0.0", "-p", "4000", "-m", "pipelines.dagster.definitions"]
    environment: *bore-env
    volumes:
      - ./inbox:/inbox
    expose:
      - "4000"
    depends_on:
      postgres: {condition: service_healthy}
      minio: {condition: service_healthy}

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

volumes:
  pgdata:
  miniodata:
