"""The code location: ``dagster dev -m pipelines.dagster.definitions``.

``defs`` is built from the process settings (``pipelines.settings.get_settings()``: BORE_STORE,
BORE_INBOX, BORE_CATALOG_URL, BORE_CONFIG, BORE_LIMITS); ``build_definitions(bore)`` takes an explicit
``BoreResource`` (tests, ``bore demo``)."""
from __future__ import annotations

import dagster as dg

from .fleet_assets import FLEET
from .io import run_memory_io_manager
from .jobs import JOBS, parallel_ingest_job
from .resources import BoreResource
from .run_assets import PER_RUN
from .sensors import SCHEDULES, all_sensors


def build_definitions(bore: BoreResource | None = None) -> dg.Definitions:
    bore = bore or BoreResource.from_settings()
    return dg.Definitions(assets=PER_RUN + FLEET, jobs=JOBS, sensors=all_sensors(bore), schedules=SCHEDULES,
                          resources={"bore": bore,
                                     # a run's in-process steps hand on their results in memory
                                     "io_manager": run_memory_io_manager})


defs = build_definitions()


def reconstruct_parallel_ingest_job():
    """The multiprocess ingest job, rebuilt from the settings in each step's process
    (``dg.reconstructable(reconstruct_parallel_ingest_job)``)."""
    return build_definitions().resolve_job_def(parallel_ingest_job.name)
