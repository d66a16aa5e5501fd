# Dagster instance of the compose deployment ($DAGSTER_HOME/dagster.yaml in the image).
# Runs, events and schedules in PostgreSQL; runs queue in the daemon, whose run launcher sends each to
# the Celery workers as one task (pipelines/dagster/celery_runs.py: broker and backend from
# BORE_CELERY_BROKER / BORE_CELERY_BACKEND); a failed run is retried (whole run, all its steps); the
# store writer pool (`stored_run` asset, pool "bore_store") takes one step at a time.
storage:
  postgres:
    postgres_db:
      username: {env: DAGSTER_PG_USER}
      password: {env: DAGSTER_PG_PASSWORD}
      hostname: {env: DAGSTER_PG_HOST}
      port: {env: DAGSTER_PG_PORT}
      db_name: {env: DAGSTER_PG_DB}
      # dagster-postgres needs psycopg2; SQLAlchemy 2.1 maps a bare postgresql:// to psycopg 3, on which
      # Dagster's event log fails ("NOTIFY run_events, $1": syntax error)
      scheme: postgresql+psycopg2

run_coordinator:
  module: dagster.core.run_coordinator
  class: QueuedRunCoordinator
  config:
    dequeue_interval_seconds: 2   # Dagster's default, 5 s, is added to every run's latency

run_launcher:
  module: pipelines.dagster.celery_runs
  class: CeleryRunLauncher

run_retries:
  enabled: true
  max_retries: 2
  retry_on_asset_or_op_failure: false

concurrency:
  runs:                 # the queued run coordinator's limits
    max_concurrent_runs: 4
    tag_concurrency_limits:
      - key: bore/launcher      # re-processing one launcher's history: one run at a time
        value: {applyLimitPerUniqueValue: true}
        limit: 1
  pools:
    default_limit: 1    # pool "bore_store": one store write at a time

telemetry:
  enabled: false
