"""The distributed code location (``pip install '.[distributed]'``):
``dagster code-server start -m pipelines.dagster.celery_definitions`` (docker-compose.yml's ``code``).

The same assets, sensors and schedule as ``pipelines.dagster.definitions``, and the same job names
(``ingest_run_job``, ``reprocess_launcher_job``, ``fleet_job``), but every step of those jobs is a
Celery task on a worker (``pipelines.dagster.celery_jobs``), and the steps' intermediate results go
where every worker reaches them (``BORE_DAGSTER_IO``). Workers run
``dagster-celery worker start -A pipelines.dagster.celery_app`` with the same environment."""
from __future__ import annotations

import warnings

import dagster as dg

from pipelines.settings import Settings, get_settings

from .celery_jobs import celery_jobs, shared_io_manager
from .fleet_assets import FLEET
from .resources import BoreResource
from .run_assets import PER_RUN
from .sensors import after_campaign_sweep, config_change_sensor, fleet_sensor, make_inbox_sensor


def build_celery_definitions(bore: BoreResource | None = None, settings: Settings | None = None) -> dg.Definitions:
    s = settings or get_settings()
    jobs = celery_jobs(s)
    ingest, reprocess, fleet = jobs["ingest_run_job"], jobs["reprocess_launcher_job"], jobs["fleet_job"]
    bore = bore or BoreResource.from_settings(s)
    resources: dict = {"bore": bore}
    io = shared_io_manager(s)
    if io is not None:
        resources["io_manager"] = io
    with warnings.catch_warnings():  # re-targeting copies the sensors: beta / supersession notes
        warnings.simplefilter("ignore")
        sensors = [make_inbox_sensor(bore, job=ingest), fleet_sensor.with_updated_job(fleet),
                   config_change_sensor.with_updated_job(reprocess)]
    return dg.Definitions(assets=PER_RUN + FLEET, jobs=[ingest, reprocess, fleet], sensors=sensors,
                          schedules=[after_campaign_sweep.with_updated_job(ingest)], resources=resources)


defs = build_celery_definitions()
