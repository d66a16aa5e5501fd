"""The asset jobs: one run's ingestion (in-process, or each step in its own process), a launcher's
re-processing, and the fleet refresh."""
from __future__ import annotations

import dagster as dg

from .fleet_assets import FLEET
from .run_assets import PER_RUN

_PER_RUN = dg.AssetSelection.assets(*PER_RUN)
#: a retried run (deploy/dagster.yaml's run_retries) executes all its steps: its steps hand their
#: results on in memory (pipelines/dagster/io.py), so a retry from the failed step would find none
WHOLE_RUN_RETRY = {"dagster/retry_strategy": "ALL_STEPS"}

ingest_job = dg.define_asset_job("ingest_run_job", selection=_PER_RUN, executor_def=dg.in_process_executor,
                                 tags=WHOLE_RUN_RETRY,
                                 description="Ingest one inspection run (a partition of bore_runs).")
reprocess_job = dg.define_asset_job("reprocess_launcher_job", selection=_PER_RUN, executor_def=dg.in_process_executor,
                                    tags=WHOLE_RUN_RETRY,
                                    description="Re-process runs of a launcher's history (requested by "
                                                "config_change_sensor when the effective config changes).")
# each step in its own process (deviation grid and straightness side by side); several runs of it at
# once are how a deployment ingests a campaign in parallel (README, Scale-out)
parallel_ingest_job = dg.define_asset_job(
    "ingest_run_multiprocess_job", selection=_PER_RUN, executor_def=dg.multiprocess_executor,
    description="Ingest one inspection run, each step in its own process (multiprocess executor).")
fleet_job = dg.define_asset_job("fleet_job", selection=dg.AssetSelection.assets(*FLEET),
                                executor_def=dg.in_process_executor, tags=WHOLE_RUN_RETRY,
                                description="Wear trends and maintenance alerts of the launchers named in the "
                                            "run config (default: every launcher).")

INGEST_JOBS = (ingest_job, reprocess_job, parallel_ingest_job)  # the jobs that materialise stored_run
JOBS = [ingest_job, reprocess_job, fleet_job, parallel_ingest_job]
