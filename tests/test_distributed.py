"""End to end on loopback: the distributed code location (``pipelines.dagster.celery_definitions``),
every step a Celery task, on two workers started with docker-compose.yml's worker command, Debian's
redis-server as broker and result backend, a Dagster instance and the run catalog on PostgreSQL, the
steps' intermediate results in a shared folder (``BORE_DAGSTER_IO``), all on 127.0.0.1.

The scenario (once, module fixture): three runs of two launchers ingested at once (three Dagster runs
in their own processes, as a run launcher starts them), the fleet job, then launcher L01 re-processed
while the test holds the store's writer lock, so that the worker taking a ``stored_run`` step blocks
inside it; that worker is killed (``kill -9`` of its process group) and the step must be redelivered
to the other worker (acks_late + the broker's visibility timeout) and the run stored exactly once.
Then the store and the catalog must equal a plain sequential ``bore ingest`` of the same runs (and
the same re-ingest of L01)."""
from __future__ import annotations

import fcntl
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import dagster as dg
import pytest
import yaml

from pipelines.dagster import celery_local
from pipelines.dagster.fleet_assets import fleet_run_config
from pipelines.dagster.run_assets import PER_RUN, RUNS
from sensors.campaign import simulate_campaign
from sensors.simulator import ScanConfig
from storage.catalog import Catalog
from storage.store import Store

from .pg import local_server

pytestmark = [pytest.mark.distributed, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
SMALL = ScanConfig(n_frames=60, points_per_frame=600)
VISIBILITY_TIMEOUT_S = 20.0
STEPS = [a.key.to_user_string() for a in PER_RUN]


def _events(instance, run_id: str) -> list[dict]:
    """Step starts and successes and the Celery worker each step task ran on, in order."""
    out = []
    for e in instance.all_logs(run_id):
        ev = e.dagster_event
        if ev is None:
            continue
        kind = ev.event_type_value
        if kind in ("STEP_START", "STEP_SUCCESS", "STEP_FAILURE"):
            out.append({"kind": kind, "step": ev.step_key, "pid": ev.pid, "t": e.timestamp})
        elif kind == "ENGINE_EVENT" and "in celery worker" in (e.message or ""):
            worker = ev.engine_event_data.metadata["Celery worker"]
            out.append({"kind": "TASK", "step": ev.step_key, "worker": getattr(worker, "value", worker),
                        "t": e.timestamp})
    return out


def _blocked_on_flock(pgid: int) -> bool:
    """A process of the group waits for a flock (a ``->`` line of /proc/locks)."""
    for line in Path("/proc/locks").read_text().splitlines():
        f = line.split()
        if len(f) > 5 and f[1] == "->" and f[2] == "FLOCK":
            try:
                if os.getpgid(int(f[5])) == pgid:
                    return True
            except (ProcessLookupError, ValueError):
                continue
    return False


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    why = celery_local.unavailable()
    if why:
        pytest.skip(f"no loopback Celery cluster: {why}")
    root = tmp_path_factory.mktemp("distributed")
    inbox, store_dir = root / "inbox", root / "store"
    l01 = simulate_campaign(inbox, "L01", shots=(0, 300), scan=SMALL, seed=11, bore_length_mm=2000.0)
    l02 = simulate_campaign(inbox, "L02", shots=(0,), scan=SMALL, seed=12, bore_length_mm=2000.0)
    paths = l01 + l02
    ids = [p.name for p in paths]
    Store(store_dir)
    out: dict = {"root": root, "store": store_dir, "paths": paths, "l01": [p.name for p in l01]}
    with local_server() as (pg_url, pg_why):
        if pg_url is None:
            pytest.skip(f"PostgreSQL not reachable: {pg_why}")
        t_start = time.monotonic()
        with celery_local.local_cluster(root / "cluster", store=str(store_dir), inbox=str(inbox), pg_server_url=pg_url,
                                        visibility_timeout_s=VISIBILITY_TIMEOUT_S) as cl:
            for name in ("w1", "w2"):
                cl.start_worker(name)
            cl.wait_for_workers(["w1", "w2"])
            instance = cl.instance()
            instance.add_dynamic_partitions(RUNS.name, ids)
            # 1. three runs at once, then the fleet refresh
            cl.wait([cl.launch("ingest_run_job", rid) for rid in ids])
            cl.wait([cl.launch("fleet_job", run_config=fleet_run_config([]))])
            # 2. L01 re-processed; its first store write blocks on the lock we hold, its worker dies
            with open(store_dir / ".lock", "a") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                procs = [cl.launch("reprocess_launcher_job", rid, tags={"bore/launcher": "L01"}) for rid in out["l01"]]
                victim, deadline = None, time.monotonic() + 180
                while victim is None:
                    assert time.monotonic() < deadline, "no stored_run step reached a worker"
                    assert all(p.popen.poll() is None for p in procs), [p.tail() for p in procs]
                    for rec in instance.get_run_records(dg.RunsFilter(job_name="reprocess_launcher_job")):
                        tasks = [e for e in _events(instance, rec.dagster_run.run_id)
                                 if e["kind"] == "TASK" and e["step"] == "stored_run"]
                        if tasks:
                            victim = tasks[0]["worker"].split("@")[0]
                            out["killed_run"] = rec.dagster_run.run_id
                            break
                    time.sleep(0.2)
                pgid = cl.workers[victim].pgid
                deadline = time.monotonic() + 60
                while not _blocked_on_flock(pgid):  # the step is inside stored_run, waiting for the store
                    assert time.monotonic() < deadline, "the stored_run step never waited for the store's lock"
                    time.sleep(0.1)
                cl.kill_worker(victim)
                out["victim"], out["kill_t"] = victim, time.time()
                fcntl.flock(lock, fcntl.LOCK_UN)
            cl.wait(procs, timeout_s=300)
            cl.wait([cl.launch("fleet_job", run_config=fleet_run_config(["L01"]))])
            out["hostnames"] = {n: cl.hostname(n) for n in ("w1", "w2")}
            out["records"] = {}
            for rec in instance.get_run_records():
                out["records"][rec.dagster_run.run_id] = {
                    "job": rec.dagster_run.job_name, "status": rec.dagster_run.status.value,
                    "partition": rec.dagster_run.tags.get("dagster/partition"), "start": rec.start_time,
                    "end": rec.end_time, "events": _events(instance, rec.dagster_run.run_id)}
            instance.dispose()
            out["home"], out["io"] = cl.home, Path(cl.env["BORE_DAGSTER_IO"])
            out["catalog_url"] = cl.env["BORE_CATALOG_URL"]
            out["pgids"] = [p.pgid for p in cl.runs + list(cl.workers.values())]
            out["worker_cmd"] = celery_local.WORKER_COMMAND
            store = Store(store_dir)
            out["tables"] = _tables(store)
            out["folders"] = sorted(str(p.relative_to(store_dir)) for p in store_dir.glob("runs/*/*/run_id=*"))
            out["leftovers"] = [p for d in (".staging", ".trash") if (store_dir / d).is_dir()
                                for p in (store_dir / d).iterdir()]
            cat = Catalog(out["catalog_url"])
            out["catalog"] = _catalog_rows(cat, store_dir)
            cat.close()
        out["elapsed_s"] = time.monotonic() - t_start
    # the reference: a plain sequential `bore ingest` of the same runs, then L01 again
    ref = root / "reference"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    env.pop("BORE_CATALOG_URL", None)
    for batch in ([str(p) for p in paths], [str(p) for p in l01]):
        r = subprocess.run([sys.executable, "-m", "pipelines.cli", "ingest", *batch, "--store", str(ref)],
                           env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
    out["ref_tables"] = _tables(Store(ref))
    cat = Catalog(f"sqlite:///{ref / 'catalog.sqlite'}")
    out["ref_catalog"] = _catalog_rows(cat, ref)
    cat.close()
    return out


VIEWS = {"runs": "run_id", "poses": "run_id, frame", "deviation": "run_id, frame, bin",
         "straightness": "run_id, frame", "region_summary": "run_id, region",
         "wear_trends": "launcher_id, region, metric", "findings": "run_id, z_min_mm, s_min_mm",
         "wear_rate_map": "launcher_id, z_mm, s_mm", "alerts": "launcher_id, metric, region, raised_run_id"}
WALL_CLOCK = {"ingested_at", "computed_at", "refreshed_at", "created_at", "updated_at"}


def _tables(store) -> dict:
    out = {}
    for view, order in VIEWS.items():
        cols = [c for c in store.query(f"SELECT * FROM {view} LIMIT 0").column_names if c not in WALL_CLOCK]
        keys = [k.strip() for k in order.split(",") if k.strip() in cols]
        sql = f"SELECT {', '.join(cols)} FROM {view}" + (f" ORDER BY {', '.join(keys)}" if keys else "")
        out[view] = store.query(sql)
    return out


CATALOG_FIELDS = ("run_id", "launcher_id", "shot_count", "status", "reason", "config_hash", "n_frames",
                  "n_frames_skipped", "rms_median_um", "store_path", "attempts", "source_path")


def _catalog_rows(cat, store_root: Path) -> dict:
    rows = {}
    for full in cat.runs():
        rows[full["run_id"]] = {k: full.get(k) for k in CATALOG_FIELDS}
        # the run's folder (its version subfolder v=<version> differs between two stores by design)
        rel = Path(full["store_path"]).relative_to(store_root)
        rows[full["run_id"]]["store_path"] = str(rel.parent if rel.name.startswith("v=") else rel)
        rows[full["run_id"]]["checks"] = sorted(str(c) for c in (full.get("checks") or []))
    alerts = sorted((a["launcher_id"], a.get("metric"), a.get("region"), a.get("level"), a.get("status"))
                    for a in cat.alerts())
    return {"runs": rows, "alerts": alerts}


def _rows(table) -> list[tuple]:
    """The rows, NaN equal to NaN (Arrow's Table.equals says NaN != NaN)."""
    nan = lambda v: "NaN" if isinstance(v, float) and math.isnan(v) else v  # noqa: E731
    return [tuple(nan(v) for v in r.values()) for r in table.to_pylist()]


def test_every_run_succeeded_and_steps_ran_on_both_workers(scenario):
    recs = scenario["records"]
    assert len(recs) == 3 + 1 + 2 + 1, {r["job"] for r in recs.values()}
    assert all(r["status"] == "SUCCESS" for r in recs.values()), {k: r["status"] for k, r in recs.items()}
    ingest = [r for r in recs.values() if r["job"] == "ingest_run_job"]
    workers = {e["worker"] for r in ingest for e in r["events"] if e["kind"] == "TASK"}
    assert workers == set(scenario["hostnames"].values()), workers
    tasks = [e for r in ingest for e in r["events"] if e["kind"] == "TASK"]
    assert len(tasks) == 3 * len(STEPS)
    # the fleet assets ran as Celery tasks too
    fleet = [r for r in recs.values() if r["job"] == "fleet_job"]
    assert all({e["step"] for e in r["events"] if e["kind"] == "TASK"} == {"wear_trends", "maintenance_alerts", "inspections"}
               for r in fleet)


def test_the_three_ingests_overlapped_in_time(scenario):
    ingest = [r for r in scenario["records"].values() if r["job"] == "ingest_run_job"]
    assert len(ingest) == 3
    assert max(r["start"] for r in ingest) < min(r["end"] for r in ingest)


def test_a_killed_worker_s_step_is_redelivered_and_the_run_stored_once(scenario):
    rec = scenario["records"][scenario["killed_run"]]
    victim, hosts = scenario["victim"], scenario["hostnames"]
    other = hosts["w2" if victim == "w1" else "w1"]
    stored = [e for e in rec["events"] if e["step"] == "stored_run"]
    tasks = [e for e in stored if e["kind"] == "TASK"]
    assert [t["worker"] for t in tasks] == [hosts[victim], other], tasks
    assert tasks[1]["t"] > scenario["kill_t"]  # redelivered after the kill, not before
    assert [e["kind"] for e in stored if e["kind"] != "TASK"] == ["STEP_START", "STEP_START", "STEP_SUCCESS"]
    # every other step of every run ran once
    for rid, r in scenario["records"].items():
        for step in {e["step"] for e in r["events"]}:
            succ = [e for e in r["events"] if e["step"] == step and e["kind"] == "STEP_SUCCESS"]
            assert len(succ) == 1, (r["job"], step, succ)
            starts = [e for e in r["events"] if e["step"] == step and e["kind"] == "STEP_START"]
            assert len(starts) == (2 if (rid, step) == (scenario["killed_run"], "stored_run") else 1)
    # one folder per run, nothing half-written left
    assert len(scenario["folders"]) == 3 and not scenario["leftovers"], scenario["folders"]


def test_store_writes_never_overlapped_across_runs(scenario):
    """The pool bore_store (limit 1): one stored_run step at a time across the orchestrators."""
    spans = []
    for _, r in scenario["records"].items():
        ev = [e for e in r["events"] if e["step"] == "stored_run" and e["kind"] in ("STEP_START", "STEP_SUCCESS")]
        if ev:
            spans.append((min(e["t"] for e in ev), max(e["t"] for e in ev)))
    spans.sort()
    assert len(spans) == 5
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:])), spans


def test_store_and_catalog_equal_a_plain_sequential_ingest(scenario):
    got, ref = scenario["tables"], scenario["ref_tables"]
    assert got["runs"].num_rows == 3 and got["deviation"].num_rows > 0
    for view in VIEWS:
        a, b = got[view], ref[view]
        assert a.column_names == b.column_names, view
        assert a.num_rows == b.num_rows, (view, a.num_rows, b.num_rows)
        diff = [(x, y) for x, y in zip(_rows(a), _rows(b)) if x != y]
        assert not diff, (view, diff[:2])
    cat, ref_cat = scenario["catalog"], scenario["ref_catalog"]
    assert set(cat["runs"]) == set(ref_cat["runs"])
    diff = {(rid, k): (v, ref_cat["runs"][rid][k]) for rid, row in cat["runs"].items() for k, v in row.items()
            if v != ref_cat["runs"][rid][k]}
    assert not diff, diff
    assert cat["alerts"] == ref_cat["alerts"]
    assert {r["status"] for r in cat["runs"].values()} == {"ingested"}
    assert [cat["runs"][r]["attempts"] for r in scenario["l01"]] == [2, 2]


def test_intermediate_results_went_to_the_shared_folder_and_nothing_survived(scenario):
    io, home = scenario["io"], scenario["home"]
    for step in STEPS[:-1]:  # stored_run returns no value
        assert list((io / step).iterdir()), step
    assert not list((home / "storage").glob("**/validated_run*"))  # not Dagster's per-instance default
    for pgid in scenario["pgids"]:
        with pytest.raises(ProcessLookupError):
            os.killpg(pgid, 0)
    assert scenario["elapsed_s"] < 300


def test_the_workers_run_the_compose_worker_command(scenario):
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert compose["services"]["worker"]["command"][:len(scenario["worker_cmd"])] == scenario["worker_cmd"]
