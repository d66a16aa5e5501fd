# The bore service: PostgreSQL (Dagster's instance storage + the run catalog), MinIO (the store's
# Parquet files), Redis (the Celery broker and result backend), the project's code location (gRPC),
# the Dagster webserver and daemon (the daemon's run launcher sends every run to the workers as one
# Celery task), the Celery workers, as many as wanted, each executing whole runs, and nginx in front
# of the UI: the one port published.
#
#   make deploy-init        (or: bore deploy init) writes .env and deploy/secrets/, once
#   mkdir -p inbox && docker compose up -d --build --scale worker=4
#   then https://HOST:8443 (Dagster UI; user BORE_UI_USER, password BORE_UI_PASSWORD from .env)
#
# Every password and key comes from the git-ignored .env: without it `docker compose` stops and names
# the command that writes it. PostgreSQL, MinIO and Redis are reachable on the compose network only
# (docker-compose.expose.yml publishes them on 127.0.0.1, for an operator on this host). The planner's
# commands run with read-only credentials: `docker compose run --rm planner plan --launcher L01`.
# Who holds which credentials, and how to rotate them: docs/security.md.
# Drop complete runs (folders with DONE) into ./inbox; the inbox sensor ingests them.
# Checked by tests/test_deploy.py and tests/test_deploy_security.py (against the Compose
# specification with check-jsonschema, the services against the code, the proxy with nginx -t and on
# loopback) and tests/test_distributed.py (the worker command on loopback); no container engine runs
# where the tests run.
name: bore

# Dagster's instance (deploy/dagster.yaml reads these): every service of the project's image
x-dagster-env: &dagster-env
  DAGSTER_HOME: /opt/dagster/home
  DAGSTER_PG_USER: bore
  DAGSTER_PG_PASSWORD: "${BORE_PG_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}"
  DAGSTER_PG_HOST: postgres
  DAGSTER_PG_PORT: "5432"
  DAGSTER_PG_DB: dagster

# the daemon's run launcher: sends runs to the workers (the broker's password; no store or catalog key)
x-launcher-env: &launcher-env
  <<: *dagster-env
  BORE_CELERY_BROKER: "redis://:${BORE_REDIS_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}@redis:6379/0"
  BORE_CELERY_BACKEND: "redis://:${BORE_REDIS_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}@redis:6379/1"

# the writers (code location, workers): the store, the catalog and the broker
x-bore-env: &bore-env
  <<: *dagster-env
  BORE_STORE: s3://bore-store/fleet
  BORE_S3_ENDPOINT: http://minio:9000
  BORE_INBOX: /inbox
  BORE_CATALOG_URL: "postgresql+psycopg://bore:${BORE_PG_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}@postgres:5432/bore_catalog"
  BORE_CELERY_BROKER: "redis://:${BORE_REDIS_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}@redis:6379/0"
  BORE_CELERY_BACKEND: "redis://:${BORE_REDIS_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}@redis:6379/1"
  AWS_ACCESS_KEY_ID: "${BORE_S3_WRITER_KEY_ID:?run make deploy-init (or bore deploy init) to write .env}"
  AWS_SECRET_ACCESS_KEY: "${BORE_S3_WRITER_SECRET:?run make deploy-init (or bore deploy init) to write .env}"
  AWS_REGION: us-east-1

# the planner's side: reads the store and the catalog with credentials that cannot write
x-reader-env: &reader-env
  BORE_READ_ONLY: "1"
  BORE_STORE: s3://bore-store/fleet
  BORE_S3_ENDPOINT: http://minio:9000
  BORE_CATALOG_URL: "postgresql+psycopg://bore_reader:${BORE_PG_READER_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}@postgres:5432/bore_catalog"
  AWS_ACCESS_KEY_ID: "${BORE_S3_READER_KEY_ID:?run make deploy-init (or bore deploy init) to write .env}"
  AWS_SECRET_ACCESS_KEY: "${BORE_S3_READER_SECRET:?run make deploy-init (or bore deploy init) to write .env}"
  AWS_REGION: us-east-1

services:
  postgres:
    image: postgres:16.6-bookworm
    environment:
      POSTGRES_PASSWORD: "${BORE_PG_ADMIN_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}"
      BORE_PG_PASSWORD: "${BORE_PG_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}"
    volumes:
      - pgdata:/var/lib/postgresql/data
      # first start only: the roles and the two databases (the reader role: the catalog's migrations)
      - ./deploy/postgres-init.sh:/docker-entrypoint-initdb.d/10-bore.sh:ro
    networks: [backend]
    expose:
      - "5432"
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U postgres -d postgres"]
      interval: 5s
      timeout: 5s
      retries: 20

  minio:
    image: minio/minio:RELEASE.2024-12-18T13-15-44Z
    command: ["server", "/data", "--address", ":9000", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: "${BORE_MINIO_ROOT_USER:?run make deploy-init (or bore deploy init) to write .env}"
      MINIO_ROOT_PASSWORD: "${BORE_MINIO_ROOT_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}"
    volumes:
      - miniodata:/data
    networks: [backend]
    expose:
      - "9000"
      - "9001"
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20

  # once per `up`: the buckets, the writer and the reader users and their policies (deploy/minio/);
  # rotating a key in .env and running `docker compose up -d` applies it
  minio-init:
    image: minio/mc:RELEASE.2024-11-21T17-21-54Z
    entrypoint: ["/bin/sh", "/deploy/minio-init.sh"]
    environment:
      MC_HOST_bore: "http://${BORE_MINIO_ROOT_USER:?run make deploy-init (or bore deploy init) to write .env}:${BORE_MINIO_ROOT_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}@minio:9000"
      BORE_S3_WRITER_KEY_ID: "${BORE_S3_WRITER_KEY_ID:?run make deploy-init (or bore deploy init) to write .env}"
      BORE_S3_WRITER_SECRET: "${BORE_S3_WRITER_SECRET:?run make deploy-init (or bore deploy init) to write .env}"
      BORE_S3_READER_KEY_ID: "${BORE_S3_READER_KEY_ID:?run make deploy-init (or bore deploy init) to write .env}"
      BORE_S3_READER_SECRET: "${BORE_S3_READER_SECRET:?run make deploy-init (or bore deploy init) to write .env}"
    volumes:
      - ./deploy/minio:/deploy:ro
    networks: [backend]
    restart: "no"
    depends_on:
      minio: {condition: service_healthy}

  redis:
    image: redis:7.4.1-bookworm
    # the password goes into a config file only the redis user reads (never on a command line,
    # which every user of the host sees in `ps`); the image's entrypoint then drops to that user
    entrypoint: ["/bin/sh", "-c", "umask 077 && printf 'requirepass %s\\n' \"$$REDIS_PASSWORD\" > /tmp/bore-redis.conf && chown redis /tmp/bore-redis.conf && exec docker-entrypoint.sh redis-server /tmp/bore-redis.conf --save '' --appendonly yes"]
    environment:
      REDIS_PASSWORD: "${BORE_REDIS_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}"
      REDISCLI_AUTH: "${BORE_REDIS_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}"
    volumes:
      - redisdata:/data
    networks: [backend]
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
    image: bore-health:0.1.0
    command: ["dagster", "instance", "concurrency", "set", "bore_store", "1"]
    environment: *dagster-env
    networks: [backend]
    restart: "no"
    depends_on:
      postgres: {condition: service_healthy}

  # once per `up`: the catalog migrated to head (the migrations create the reader role bore_reader,
  # SELECT only) and the reader's password set from .env
  catalog:
    image: bore-health:0.1.0
    command: ["bore", "deploy", "catalog"]
    environment:
      <<: *bore-env
      BORE_CATALOG_READER_PASSWORD: "${BORE_PG_READER_PASSWORD:?run make deploy-init (or bore deploy init) to write .env}"
    networks: [backend]
    restart: "no"
    depends_on:
      postgres: {condition: service_healthy}

  code:
    build: .
    image: bore-health:0.1.0
    command: ["dagster", "code-server", "start", "-h", "0.0.0.0", "-p", "4000", "-m", "pipelines.dagster.celery_definitions"]
    environment: *bore-env
    volumes:
      - ./inbox:/inbox
    networks: [backend]
    expose:
      - "4000"
    depends_on:
      postgres: {condition: service_healthy}
      minio: {condition: service_healthy}
      redis: {condition: service_healthy}
      pools: {condition: service_completed_successfully}
      catalog: {condition: service_completed_successfully}
      minio-init: {condition: service_completed_successfully}

  # the UI, on the compose networks only: reached through the proxy
  webserver:
    image: bore-health:0.1.0
    command: ["dagster-webserver", "-h", "0.0.0.0", "-p", "3000", "-w", "/opt/dagster/app/workspace.yaml"]
    environment: *dagster-env
    networks: [backend, edge]
    expose:
      - "3000"
    depends_on:
      postgres: {condition: service_healthy}
      code: {condition: service_started}

  daemon:
    image: bore-health:0.1.0
    command: ["dagster-daemon", "run", "-w", "/opt/dagster/app/workspace.yaml"]
    environment: *launcher-env
    networks: [backend]
    depends_on:
      postgres: {condition: service_healthy}
      redis: {condition: service_healthy}
      code: {condition: service_started}

  # the runs: `docker compose up --scale worker=N`; no container_name and no published ports, so any
  # number of them can run; each executes as many whole runs at once as it has cores
  worker:
    image: bore-health:0.1.0
    command: ["dagster-celery", "worker", "start", "-A", "pipelines.dagster.celery_app", "-l", "WARNING"]
    environment: *bore-env
    volumes:
      - ./inbox:/inbox
    networks: [backend]
    stop_grace_period: 2m   # a warm shutdown lets the running runs finish
    depends_on:
      postgres: {condition: service_healthy}
      minio: {condition: service_healthy}
      redis: {condition: service_healthy}
      pools: {condition: service_completed_successfully}
      catalog: {condition: service_completed_successfully}
      minio-init: {condition: service_completed_successfully}
      code: {condition: service_started}

  # the one published port: the Dagster UI behind basic auth over TLS (deploy/nginx/bore.conf; the
  # htpasswd and the certificate from deploy/secrets/, written by make deploy-init)
  proxy:
    image: nginx:1.27.3-alpine
    ports:
      - "${BORE_UI_BIND:-0.0.0.0}:${BORE_UI_PORT:-8443}:8443"
    volumes:
      - {type: bind, source: ./deploy/nginx/bore.conf, target: /etc/nginx/conf.d/default.conf, read_only: true}
      - {type: bind, source: ./deploy/secrets/htpasswd, target: /etc/nginx/htpasswd, read_only: true,
         bind: {create_host_path: false}}
      - {type: bind, source: ./deploy/secrets/tls.crt, target: /etc/nginx/certs/tls.crt, read_only: true,
         bind: {create_host_path: false}}
      - {type: bind, source: ./deploy/secrets/tls.key, target: /etc/nginx/certs/tls.key, read_only: true,
         bind: {create_host_path: false}}
    networks: [edge]
    depends_on:
      webserver: {condition: service_started}

  # the planner's commands, with read-only credentials (not started by `up`):
  #   docker compose run --rm planner plan --launcher L01
  #   docker compose run --rm planner report --launcher L01 --out /reports/report-L01.html
  #   docker compose run --rm planner query "SELECT * FROM region_summary"
  planner:
    image: bore-health:0.1.0
    profiles: ["planner"]
    entrypoint: ["bore"]
    command: ["--help"]
    environment: *reader-env
    working_dir: /reports
    volumes:
      - ./reports:/reports
    networks: [backend]
    depends_on:
      catalog: {condition: service_completed_successfully}
      minio-init: {condition: service_completed_successfully}

networks:
  backend: {}   # the databases, the broker, the object store and the project's services
  edge: {}      # the proxy and the webserver only: the proxy reaches nothing else

volumes:
  pgdata:
  miniodata:
  redisdata:
