"""The Dagster definitions run in-process over an inbox (what ``bore demo`` does): one tick of the
inbox sensor, the ingest job for each run it requests, then one tick of the fleet sensor and the
fleet job it requests. The instance is a real on-disk one (``home``), so
``DAGSTER_HOME=home dagster dev -m pipelines.dagster.definitions`` shows the runs, their lineage,
checks and metadata afterwards."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator

import dagster as dg

from .definitions import build_definitions
from .resources import BoreResource
from .run_assets import RUNS
from .sensors import STORED_RUN, fleet_sensor, inbox_tick

QUIET = {"loggers": {"console": {"config": {"log_level": "WARNING"}}}}


def run_inbox_in_process(inbox: Path, store_dir: Path, home: Path, catalog_url: str | None = None) -> Iterator[str]:
    """Yields one line per Dagster run (the ingest of each run, then the fleet refresh)."""
    home = Path(home).absolute()
    home.mkdir(parents=True, exist_ok=True)
    if not (home / "dagster.yaml").exists():
        (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    s = BoreResource.from_settings()  # the stage settings and limits of the environment
    bore = BoreResource(store_dir=str(Path(store_dir).absolute()), inbox_dir=str(Path(inbox).absolute()),
                        catalog_url=catalog_url, config_path=s.config_path, limits_path=s.limits_path)
    defs = build_definitions(bore)
    with dg.DagsterInstance.from_config(str(home)) as instance:
        with dg.build_sensor_context(instance=instance) as ctx:
            tick = inbox_tick(ctx, bore)
        requests = list(tick.run_requests or [])
        instance.add_dynamic_partitions(RUNS.name, [r.partition_key for r in requests])
        job = defs.resolve_job_def("ingest_run_job")
        for rr in requests:
            t0 = time.perf_counter()
            res = job.execute_in_process(partition_key=rr.partition_key, instance=instance, raise_on_error=False,
                                         run_config=QUIET, tags={"dagster/run_key": rr.run_key})
            checks = res.get_asset_check_evaluations()
            ok = sum(c.passed for c in checks)
            state = "ingested" if res.success else "FAILED"
            yield (f"{rr.partition_key}: {state}, checks {ok}/{len(checks)} passed, "
                   f"{time.perf_counter() - t0:.1f} s (dagster run {res.run_id[:8]})")
        with dg.build_multi_asset_sensor_context(monitored_assets=[STORED_RUN], instance=instance,
                                                 definitions=defs) as ctx:
            req = fleet_sensor(ctx)
        if not isinstance(req, dg.RunRequest):
            yield f"fleet_job: not requested ({getattr(req, 'skip_message', req)})"
            return
        res = defs.resolve_job_def("fleet_job").execute_in_process(
            instance=instance, raise_on_error=False, run_config={**QUIET, **req.run_config},
            tags={"dagster/run_key": req.run_key})
        yield f"fleet_job (wear_trends, maintenance_alerts): {'ok' if res.success else 'FAILED'}"
