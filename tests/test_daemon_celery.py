"""The daemon drives the workers, end to end, on loopback (issue 22 item 3).

``dagster-daemon run -m pipelines.dagster.celery_definitions`` (sensors, the run queue, the default
the Celery run launcher) over a Dagster instance on PostgreSQL, one Celery worker started with
docker-compose.yml's worker command, redis-server as broker and result backend, the run catalog on
PostgreSQL. Nothing is launched by the test: it drops three small runs of two launchers into the
inbox as the trolley does (files first, ``DONE`` last) and waits. Asserted: the inbox sensor
requested every run once and the queue launched each as an ``ingest_run_job``, one Celery task
executed whole by the worker (every step in the worker's process); the fleet sensor then requested
a ``fleet_job`` (a Celery task too) after the last run was stored; the store, dataset by dataset,
and the catalog equal a plain sequential ``bore ingest`` of the same runs. Twice: the store in a
folder, and the store on S3 (the loopback moto server of the S3 tests)."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import dagster as dg
import pytest

from pipelines.bench.live import deliver, wait_until
from pipelines.dagster import celery_local
from pipelines.dagster.run_assets import PER_RUN
from sensors.campaign import simulate_campaign
from sensors.simulator import ScanConfig
from storage import open_store
from storage.catalog import Catalog

from .pg import local_server

pytestmark = [pytest.mark.distributed, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
SMALL = ScanConfig(n_frames=60, points_per_frame=600)
STEPS = {a.key.to_user_string() for a in PER_RUN}
FLEET_STEPS = {"wear_trends", "maintenance_alerts", "inspections"}
VIEWS = {"runs": "run_id", "poses": "run_id, frame", "deviation": "run_id, frame, bin",
         "straightness": "run_id, frame", "region_summary": "run_id, region",
         "wear_trends": "launcher_id, region, metric", "findings": "run_id, z_min_mm, s_min_mm",
         "wear_rate_map": "launcher_id, z_mm, s_mm", "alerts": "launcher_id, metric, region, raised_run_id"}
WALL_CLOCK = {"ingested_at", "computed_at", "refreshed_at", "created_at", "updated_at"}
WHERE_FROM = {"source_path"}  # the inbox copy here, the simulator's folder for the reference
CATALOG_FIELDS = ("run_id", "launcher_id", "shot_count", "status", "reason", "config_hash", "n_frames",
                  "n_frames_skipped", "rms_median_um", "attempts")


def _tables(store) -> dict:
    out = {}
    for view, order in VIEWS.items():
        cols = [c for c in store.query(f"SELECT * FROM {view} LIMIT 0").column_names if c not in WALL_CLOCK | WHERE_FROM]
        keys = [k.strip() for k in order.split(",") if k.strip() in cols]
        sql = f"SELECT {', '.join(cols)} FROM {view}" + (f" ORDER BY {', '.join(keys)}" if keys else "")
        nan = lambda v: "NaN" if isinstance(v, float) and math.isnan(v) else v  # noqa: E731
        out[view] = (cols, [tuple(nan(v) for v in r.values()) for r in store.query(sql).to_pylist()])
    return out


def _catalog(url: str) -> dict:
    cat = Catalog(url)
    try:
        runs = {r["run_id"]: {**{k: r.get(k) for k in CATALOG_FIELDS},
                              "checks": sorted(str(c) for c in (r.get("checks") or []))} for r in cat.runs()}
        alerts = sorted((a["launcher_id"], a.get("metric"), a.get("region"), a.get("level"), a.get("status"))
                        for a in cat.alerts())
    finally:
        cat.close()
    return {"runs": runs, "alerts": alerts}


def _celery_runs(instance, run_id: str) -> dict:
    """Who executed a run: the worker's engine events (one per delivery) and its steps' processes."""
    tasks, pids = [], set()
    for e in instance.all_logs(run_id):
        ev = e.dagster_event
        if ev is None:
            continue
        if ev.event_type_value == "ENGINE_EVENT" and "in celery worker" in (e.message or ""):
            pid = ev.engine_event_data.metadata["pid"]
            tasks.append(getattr(pid, "value", pid))
        elif ev.event_type_value == "STEP_START":
            pids.add((ev.step_key, ev.pid))
    return {"tasks": tasks, "steps": sorted(pids)}


def _in_one_worker(celery: dict, steps: set) -> bool:
    """One Celery task executed the run, every step of it in that worker process."""
    return (len(celery["tasks"]) == 1 and {s for s, _ in celery["steps"]} == steps
            and {p for _, p in celery["steps"]} == set(celery["tasks"]))


@pytest.fixture(scope="module")
def pg_server():
    why = celery_local.unavailable()
    if why:
        pytest.skip(f"no loopback Celery cluster: {why}")
    with local_server() as (url, why):
        if url is None:
            pytest.skip(f"PostgreSQL not reachable: {why}")
        yield url


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> list[Path]:
    sim = tmp_path_factory.mktemp("daemon-sim")
    paths = (simulate_campaign(sim, "L01", shots=(0, 300), scan=SMALL, seed=21, bore_length_mm=2000.0)
             + simulate_campaign(sim, "L02", shots=(0,), scan=SMALL, seed=22, bore_length_mm=2000.0))
    return paths  # deliver() copies them without DONE, then writes DONE last


@pytest.fixture(scope="module")
def reference(runs, tmp_path_factory) -> dict:
    """A plain sequential ``bore ingest`` of the same runs (folder store, SQLite catalog)."""
    ref = tmp_path_factory.mktemp("daemon-ref") / "store"
    env = {k: v for k, v in os.environ.items() if not k.startswith("BORE_")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    r = subprocess.run([sys.executable, "-m", "pipelines.cli", "ingest", *map(str, runs), "--store", str(ref)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return {"tables": _tables(open_store(str(ref))), "catalog": _catalog(f"sqlite:///{ref / 'catalog.sqlite'}")}


def _drive(root: Path, runs: list[Path], pg_url: str, store: str, extra_env: dict) -> dict:
    """Worker and daemon up, the runs dropped into the inbox, then wait for the fleet refresh."""
    inbox = root / "inbox"
    inbox.mkdir(parents=True)
    with celery_local.local_cluster(root / "cluster", store=store, inbox=str(inbox), pg_server_url=pg_url,
                                    extra_env=extra_env, max_concurrent_runs=4) as cl:
        cl.start_worker("w1", concurrency=2)
        daemon = cl.start_daemon()
        cl.wait_for_workers(["w1"])
        alive = lambda: None if daemon.alive() else f"the daemon died: {daemon.tail()}"  # noqa: E731
        for p in runs:
            deliver(p, inbox)
        instance = cl.instance()
        cat = Catalog(cl.env["BORE_CATALOG_URL"])

        def stored():
            rows = cat.runs()
            assert not [r for r in rows if r["status"] == "failed"], [r["reason"] for r in rows]
            return rows if len(rows) == len(runs) and {r["status"] for r in rows} == {"ingested"} else None

        rows = wait_until("every run ingested", stored, 420, alive=alive)
        last = max(r["finished_at"].timestamp() for r in rows)
        cat.close()

        def refreshed():
            recs = instance.get_run_records(dg.RunsFilter(job_name="fleet_job"))
            assert not [r for r in recs if r.dagster_run.status == dg.DagsterRunStatus.FAILURE], "fleet_job failed"
            ok = [r for r in recs if r.dagster_run.status == dg.DagsterRunStatus.SUCCESS and r.start_time >= last]
            busy = instance.get_runs_count(dg.RunsFilter(statuses=[dg.DagsterRunStatus.QUEUED,
                                                                    dg.DagsterRunStatus.STARTING,
                                                                    dg.DagsterRunStatus.STARTED]))
            return ok if ok and not busy else None

        wait_until("the fleet sensor's refresh", refreshed, 240, alive=alive)
        out = {"records": [], "catalog": _catalog(cl.env["BORE_CATALOG_URL"])}
        for rec in instance.get_run_records():
            run = rec.dagster_run
            out["records"].append({"job": run.job_name, "status": run.status, "tags": dict(run.tags),
                                   "start": rec.start_time, "celery": _celery_runs(instance, run.run_id)})
        out["last_stored"] = last
        instance.dispose()
        out["tables"] = _tables(open_store(store, s3_endpoint=extra_env.get("BORE_S3_ENDPOINT")))
        out["daemon_pgid"] = daemon.pgid
        out["pickles"] = [str(p) for p in (cl.home / "storage").glob("**/validated_run*")]
    return out


def _check(got: dict, runs: list[Path], reference: dict) -> None:
    ingest = [r for r in got["records"] if r["job"] == "ingest_run_job"]
    # the inbox sensor requested every run once; the queue launched them; each run one Celery task
    assert sorted(r["tags"].get("dagster/partition") for r in ingest) == sorted(p.name for p in runs)
    assert all(r["tags"].get("dagster/sensor_name") == "inbox_sensor" for r in ingest), [r["tags"] for r in ingest]
    assert all(r["status"] == dg.DagsterRunStatus.SUCCESS for r in ingest)
    assert all(_in_one_worker(r["celery"], STEPS) for r in ingest), [r["celery"] for r in ingest]
    # the fleet sensor refreshed after the last store write, on a worker
    fleet = [r for r in got["records"] if r["job"] == "fleet_job"]
    assert fleet and all(r["tags"].get("dagster/sensor_name") == "fleet_sensor" for r in fleet)
    assert all(r["status"] == dg.DagsterRunStatus.SUCCESS and _in_one_worker(r["celery"], FLEET_STEPS) for r in fleet)
    assert {j for r in got["records"] for j in [r["job"]]} == {"ingest_run_job", "fleet_job"}
    # the store equals a plain sequential `bore ingest`, dataset by dataset
    assert got["tables"]["runs"][1] and got["tables"]["deviation"][1]
    for view in VIEWS:
        (cols, rows), (ref_cols, ref_rows) = got["tables"][view], reference["tables"][view]
        assert cols == ref_cols, view
        assert len(rows) == len(ref_rows), (view, len(rows), len(ref_rows))
        diff = [(a, b) for a, b in zip(rows, ref_rows) if a != b]
        assert not diff, (view, sorted({c for a, b in diff for c, x, y in zip(cols, a, b) if x != y}), diff[:1])
    assert got["catalog"] == reference["catalog"]
    assert not got["pickles"]  # the steps handed their results on in memory, not through files


def test_the_daemon_ingests_the_inbox_through_celery(pg_server, runs, reference, tmp_path):
    got = _drive(tmp_path, runs, pg_server, str(tmp_path / "store"), {})
    _check(got, runs, reference)
    assert not _group_members(got["daemon_pgid"])  # the daemon, its code server and run processes are gone


def _group_members(pgid: int) -> list[str]:
    """Live (not zombie) processes of a process group, from /proc."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                f = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(f[2]) == pgid and f[0] != "Z":
                out.append(f"{d.name} {(d / 'cmdline').read_bytes()[:80]!r}")
    return out


@pytest.mark.s3
def test_the_daemon_ingests_the_inbox_through_celery_onto_s3(pg_server, runs, reference, tmp_path):
    from tests.helpers import moto_server

    with moto_server() as url:
        env = {"BORE_S3_ENDPOINT": url, "AWS_ACCESS_KEY_ID": "bore-test", "AWS_SECRET_ACCESS_KEY": "bore-test-secret",
               "AWS_REGION": "us-east-1"}
        old = {k: os.environ.get(k) for k in env}
        os.environ.update({k: v for k, v in env.items() if k.startswith("AWS_")})  # the test's own S3 reads
        try:
            got = _drive(tmp_path, runs, pg_server, "s3://bore-daemon/fleet", env)
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
    _check(got, runs, reference)
