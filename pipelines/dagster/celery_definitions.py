"""The Celery deployment's code location (``pip install '.[distributed]'``):
``dagster code-server start -m pipelines.dagster.celery_definitions`` (docker-compose.yml's ``code``),
and what the Celery workers load (``pipelines.dagster.celery_app``).

The same definitions as ``pipelines.dagster.definitions``: the assets, the sensors, the schedule and
the jobs under the same names (``ingest_run_job``, ``reprocess_launcher_job``, ``fleet_job``), each
run's steps in one process, handing their results on in memory. What makes the deployment
distributed is the instance's run launcher (``pipelines.dagster.celery_runs.CeleryRunLauncher``):
every run is one Celery task, executed whole by a worker (``pipelines.dagster.celery_jobs``)."""
from __future__ import annotations

from .definitions import build_definitions

defs = build_definitions()
