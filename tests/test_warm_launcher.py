"""The warm run launcher (pipelines/dagster/warm.py) under the real daemon, as ``make dagster`` runs
it: ``dagster-daemon run -m pipelines.dagster.definitions`` over a Dagster home holding
``pipelines/dagster/dagster-dev.yaml`` (SQLite instance, no run queue but the workers'), a folder store,
SQLite catalog. Two runs dropped into the inbox must both be executed by the same long-lived warm
worker process (one process, one load of the libraries and kernels, no per-run process), the fleet
sensor's refresh too, and the store must equal a plain sequential ``bore ingest``."""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import dagster as dg
import pytest

from pipelines.bench.live import deliver, wait_until
from pipelines.dagster.celery_local import BIN, Process
from sensors.campaign import simulate_campaign
from sensors.simulator import ScanConfig
from storage.catalog import Catalog
from storage.store import Store

pytestmark = [pytest.mark.dagster, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
SMALL = ScanConfig(n_frames=60, points_per_frame=600)
SKIP = {"ingested_at", "computed_at", "refreshed_at", "created_at", "updated_at", "source_path"}
VIEWS = {"runs": "run_id", "poses": "run_id, frame", "deviation": "run_id, frame, bin",
         "region_summary": "run_id, region", "wear_trends": "launcher_id, region, metric"}


def _tables(store_dir: Path) -> dict:
    store, out = Store(store_dir), {}
    for view, order in VIEWS.items():
        cols = [c for c in store.query(f"SELECT * FROM {view} LIMIT 0").column_names if c not in SKIP]
        nan = lambda v: "NaN" if isinstance(v, float) and math.isnan(v) else v  # noqa: E731
        out[view] = [tuple(nan(v) for v in r.values())
                     for r in store.query(f"SELECT {', '.join(cols)} FROM {view} ORDER BY {order}").to_pylist()]
    return out


def _pids(instance, run_id: str) -> set[int]:
    """The pids of dagster's 'Started process for run (pid: N)' engine events of a run."""
    return {int(m.group(1)) for e in instance.all_logs(run_id)
            if (m := re.search(r"Started process for run \(pid: (\d+)\)", e.message or ""))}


def test_runs_go_to_one_warm_worker(tmp_path):
    sim = tmp_path / "sim"
    runs = simulate_campaign(sim, "L01", shots=(0, 300), scan=SMALL, seed=31, bore_length_mm=2000.0)
    home, inbox, store = tmp_path / "home", tmp_path / "inbox", tmp_path / "store"
    home.mkdir()
    inbox.mkdir()
    (home / "dagster.yaml").write_text((ROOT / "pipelines" / "dagster" / "dagster-dev.yaml").read_text())
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("BORE_")},
           "DAGSTER_HOME": str(home), "BORE_STORE": str(store), "BORE_INBOX": str(inbox),
           "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    daemon = Process("daemon", [str(BIN / "dagster-daemon"), "run", "-m", "pipelines.dagster.definitions"],
                     env, tmp_path, tmp_path / "daemon.log")
    alive = lambda: None if daemon.alive() else f"the daemon died: {daemon.tail()}"  # noqa: E731
    try:
        for p in runs:
            deliver(p, inbox)
        Store(store)
        cat = Catalog(None, store_root=store)

        def ingested():
            rows = cat.runs()
            assert not [r for r in rows if r["status"] == "failed"], [r["reason"] for r in rows]
            return rows if len(rows) == 2 and {r["status"] for r in rows} == {"ingested"} else None

        rows = wait_until("both runs ingested", ingested, 420, alive=alive)
        last = max(r["finished_at"].timestamp() for r in rows)
        cat.close()
        with dg.DagsterInstance.from_config(str(home)) as instance:
            def refreshed():
                recs = instance.get_run_records(dg.RunsFilter(job_name="fleet_job",
                                                              statuses=[dg.DagsterRunStatus.SUCCESS]))
                return [r for r in recs if r.start_time >= last] or None

            wait_until("the fleet refresh", refreshed, 240, alive=alive)
            recs = instance.get_run_records()
            pids = {r.dagster_run.job_name + ":" + (r.dagster_run.tags.get("dagster/partition") or ""):
                    _pids(instance, r.dagster_run.run_id) for r in recs}
            statuses = {r.dagster_run.status for r in recs}
        worker_pid = int((home / "warm" / "w1.pid").read_text())
        worker_alive = Path(f"/proc/{worker_pid}").exists()
    finally:
        daemon.stop(grace_s=20)
    assert statuses == {dg.DagsterRunStatus.SUCCESS}
    assert {p.name for p in runs} == {k.split(":", 1)[1] for k in pids if k.startswith("ingest_run_job:")}
    # every run, the fleet job included, ran in the one warm worker: no process per run
    assert all(v == {worker_pid} for v in pids.values()), (pids, worker_pid)
    assert worker_alive
    # the worker left with the daemon that started it
    wait_until("the warm worker's exit", lambda: not Path(f"/proc/{worker_pid}").exists()
               or Path(f"/proc/{worker_pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z", 30)
    ref = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "pipelines.cli", "ingest", *map(str, runs), "--store", str(ref)],
                       env={k: v for k, v in env.items() if not k.startswith("BORE_") and k != "DAGSTER_HOME"},
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    got, want = _tables(store), _tables(ref)
    assert got["runs"] and got["wear_trends"]
    assert got == want
