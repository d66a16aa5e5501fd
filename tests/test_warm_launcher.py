"""``make dagster`` (pipelines/dagster/local.py: the UI, the daemon and one code server) and the warm
run launcher (pipelines/dagster/warm.py) under it, over a Dagster home holding
``pipelines/dagster/dagster-dev.yaml`` (SQLite instance, no run queue but the workers'), a folder store,
SQLite catalog. Two runs dropped into the inbox must both be executed by the same long-lived warm
worker process (one process, one load of the libraries and kernels, no per-run process), the fleet
sensor's refresh too, and the store must equal a plain sequential ``bore ingest``. Its processes
go together: one of them dying stops the others (and the launcher says which), and a ``kill -9`` of
the launcher leaves none behind."""
from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import dagster as dg
import pytest

from pipelines.bench.live import MAKE_DAGSTER_ARGS, _name, _tree, deliver, wait_until
from pipelines.dagster.celery_local import Process, free_port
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


def _home(tmp_path: Path) -> tuple[Path, dict]:
    """A Dagster home holding pipelines/dagster/dagster-dev.yaml, and the environment of a deployment
    over it (store and inbox under ``tmp_path``)."""
    home = tmp_path / "home"
    home.mkdir()
    (home / "dagster.yaml").write_text((ROOT / "pipelines" / "dagster" / "dagster-dev.yaml").read_text())
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("BORE_")}, "DAGSTER_HOME": str(home),
           "BORE_STORE": str(tmp_path / "store"), "BORE_INBOX": str(tmp_path / "inbox"),
           "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    return home, env


def _make_dagster(env: dict, root: Path) -> Process:
    """``make dagster``'s command (``pipelines.bench.live.MAKE_DAGSTER_ARGS``), its UI on a free port,
    once that answers."""
    from pipelines.bench.live import start_dagster_dev

    proc, _ = start_dagster_dev(env, root, free_port(), kind="local")
    return proc


def _living(pids: list[int]) -> list[int]:
    """Those of ``pids`` still running (a zombie is not)."""
    def running(p):
        try:
            return Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
        except OSError:
            return False
    return [p for p in pids if running(p)]


def test_a_kill_9_of_make_dagster_leaves_none_of_its_processes(tmp_path):
    """Its code server on a private socket; a second one over the same home refused; after a
    ``kill -9`` of the launcher none of its processes runs on and the home's lock is free."""
    import fcntl

    home, env = _home(tmp_path)
    proc = _make_dagster(env, tmp_path)
    sock = tmp_path / "unknown" / "code.sock"
    try:
        # the code server listens on a Unix socket in a folder only this user may enter, not on a port
        sock = Path(re.search(r'socket: "(.*)"', (home / "local-workspace.yaml").read_text()).group(1))
        assert sock.is_socket() and sock.parent.stat().st_mode & 0o077 == 0
        # a second one over the same home is refused, and says why
        second = subprocess.run([sys.executable, *MAKE_DAGSTER_ARGS, "-p", str(free_port())], env=env,
                                capture_output=True, text=True, timeout=60)
        assert second.returncode == 2 and "another `make dagster`" in second.stderr, second.stderr
        tree = _tree(proc.popen.pid)
        names = " | ".join(_name(p) for p in tree)
        assert all(n in names for n in ("dagster api grpc", "dagster-webserver", "dagster-daemon")), names
        os.kill(proc.popen.pid, signal.SIGKILL)  # the launcher alone, not its process group
        wait_until("its children's exit", lambda: not _living(tree), 30)
        with open(home / "local.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)  # raises if anything still held it
    finally:
        shutil.rmtree(sock.parent, ignore_errors=True)  # a kill -9 leaves the launcher no time to remove it
        proc.stop(grace_s=10)


def test_runs_go_to_one_warm_worker(tmp_path):
    sim = tmp_path / "sim"
    runs = simulate_campaign(sim, "L01", shots=(0, 300), scan=SMALL, seed=31, bore_length_mm=2000.0)
    home, env = _home(tmp_path)
    inbox, store = tmp_path / "inbox", tmp_path / "store"
    inbox.mkdir()
    deployment = _make_dagster(env, tmp_path)
    alive = lambda: None if deployment.alive() else f"make dagster died: {deployment.tail()}"  # noqa: E731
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
        # one of the three dies: the launcher stops the others, says which, and exits non-zero
        tree = _tree(deployment.popen.pid)
        (dagster_daemon,) = [p for p in tree if "dagster-daemon" in _name(p)]
        os.kill(dagster_daemon, signal.SIGKILL)
        assert deployment.popen.wait(60) == 1
        assert "the daemon exited with status -9; stopped the others" in deployment.tail()
        wait_until("every process of make dagster gone", lambda: not _living(tree), 30)
    finally:
        deployment.stop(grace_s=20)
    assert statuses == {dg.DagsterRunStatus.SUCCESS}
    assert {p.name for p in runs} == {k.split(":", 1)[1] for k in pids if k.startswith("ingest_run_job:")}
    # every run, the fleet job included, ran in the one warm worker: no process per run
    assert all(v == {worker_pid} for v in pids.values()), (pids, worker_pid)
    assert worker_alive
    # the worker left with the daemon that started it (its parent)
    wait_until("the warm worker's exit", lambda: not _living([worker_pid]), 30)
    ref = tmp_path / "ref"
    r = subprocess.run([sys.executable, "-m", "pipelines.cli", "ingest", *map(str, runs), "--store", str(ref)],
                       env={k: v for k, v in env.items() if not k.startswith("BORE_") and k != "DAGSTER_HOME"},
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    got, want = _tables(store), _tables(ref)
    assert got["runs"] and got["wear_trends"]
    assert got == want
