"""End to end on loopback: the Celery deployment (``pipelines.dagster.celery_definitions``, every
run one Celery task, ``pipelines.dagster.celery_runs.CeleryRunLauncher``), on two workers started
with docker-compose.yml's worker command, Debian's redis-server as broker and result backend, a
Dagster instance and the run catalog on PostgreSQL, all on 127.0.0.1.

The scenario (once, module fixture): three runs of two launchers launched at once through the
instance (as the daemon's run queue does), the fleet job, then launcher L01's two runs re-processed
while the test holds the store's writer lock, so that the worker whose run reaches ``stored_run``
blocks inside it, holding the pool ``bore_store``'s one slot, while the other worker's run waits for
that slot. That first worker is killed (``kill -9`` of its process group). Its run's message must
be redelivered (acks_late + the broker's visibility timeout); the other worker's run must not wait
for ever for the dead worker's slot (its heartbeat stops: the slot is freed); the killed run must be
resumed on the other worker and stored exactly once. Then the store and the catalog must equal a
plain sequential ``bore ingest`` of the same runs (and the same re-ingest of L01). Last, a run the
surviving worker is executing is terminated (the UI's terminate, through the launcher): it must end
CANCELED within seconds, and the worker must execute the next run."""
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
    """Step starts and successes, and the Celery worker that took the run (each delivery), in order."""
    out = []
    for e in instance.all_logs(run_id):
        ev = e.dagster_event
        if ev is None:
            continue
        kind = ev.event_type_value
        if kind in ("STEP_START", "STEP_SUCCESS", "STEP_FAILURE"):
            out.append({"kind": kind, "step": ev.step_key, "pid": ev.pid, "t": e.timestamp})
        elif kind == "ENGINE_EVENT" and "in celery worker" in (e.message or ""):
            meta = ev.engine_event_data.metadata
            value = lambda k: getattr(meta[k], "value", meta[k])  # noqa: E731
            out.append({"kind": "TASK", "step": None, "worker": value("Celery worker"), "pid": value("pid"),
                        "resumed": value("resumed"), "t": e.timestamp})
        elif kind == "ENGINE_EVENT" and "No heartbeat from its Celery worker" in (e.message or ""):
            out.append({"kind": "FREED", "step": None, "t": e.timestamp})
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
            # 2. L01 re-processed; the first store write blocks on the lock we hold, its worker dies
            with open(store_dir / ".lock", "a") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                procs = [cl.launch("reprocess_launcher_job", rid, tags={"bore/launcher": "L01"}) for rid in out["l01"]]
                victim, deadline = None, time.monotonic() + 180
                while victim is None:
                    assert time.monotonic() < deadline, "no stored_run step started"
                    assert not any(cl.finished(r) for r in procs), "a re-processing run ended with the store locked"
                    for rid in procs:
                        ev = _events(instance, rid)
                        if any(e["kind"] == "STEP_START" and e["step"] == "stored_run" for e in ev):
                            victim = [e for e in ev if e["kind"] == "TASK"][-1]["worker"].split("@")[0]
                            out["killed_run"] = rid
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
            out["home"] = cl.home
            out["catalog_url"] = cl.env["BORE_CATALOG_URL"]
            out["pgids"] = [p.pgid for p in cl.workers.values()]
            out["worker_cmd"] = celery_local.WORKER_COMMAND
            store = Store(store_dir)
            out["tables"] = _tables(store)
            out["folders"] = sorted(str(p.relative_to(store_dir)) for p in store_dir.glob("runs/*/*/run_id=*"))
            out["leftovers"] = [p for d in (".staging", ".trash") if (store_dir / d).is_dir()
                                for p in (store_dir / d).iterdir()]
            cat = Catalog(out["catalog_url"])
            out["catalog"] = _catalog_rows(cat, store_dir)
            cat.close()
            # 3. a terminate (the UI's) of a run the surviving worker is executing; the worker lives on
            (big,) = simulate_campaign(inbox, "L03", shots=(0,), scan=ScanConfig(n_frames=3000, points_per_frame=600),
                                       seed=13, bore_length_mm=6000.0)
            launcher = cl.instance()
            launcher.add_dynamic_partitions(RUNS.name, [big.name])
            rid = cl.launch("ingest_run_job", big.name)
            deadline = time.monotonic() + 60
            while launcher.get_run_by_id(rid).status != dg.DagsterRunStatus.STARTED:
                assert time.monotonic() < deadline and not cl.finished(rid), "the run to terminate never started"
                time.sleep(0.05)
            t_term = time.monotonic()
            out["terminate_accepted"] = launcher.run_launcher.terminate(rid)
            while not cl.finished(rid):
                assert time.monotonic() < t_term + 60, "the terminated run did not end"
                time.sleep(0.05)
            run = launcher.get_run_by_id(rid)
            out["terminated"] = {"status": run.status.value, "s": time.monotonic() - t_term,
                                 "messages": [e.message or "" for e in launcher.all_logs(rid)]}
            cl.wait([cl.launch("fleet_job", run_config=fleet_run_config(["L01"]))])  # the worker still serves
            out["after_terminate_ok"] = True
            launcher.dispose()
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


def test_every_run_succeeded_each_in_one_worker_process_and_both_workers_took_runs(scenario):
    recs = scenario["records"]
    assert len(recs) == 3 + 1 + 2 + 1, {r["job"] for r in recs.values()}
    assert all(r["status"] == "SUCCESS" for r in recs.values()), {k: r["status"] for k, r in recs.items()}
    ingest = [r for r in recs.values() if r["job"] == "ingest_run_job"]
    tasks = [[e for e in r["events"] if e["kind"] == "TASK"] for r in ingest]
    assert [len(t) for t in tasks] == [1, 1, 1]  # one Celery task per run
    assert {t[0]["worker"] for t in tasks} == set(scenario["hostnames"].values())
    for r, (task,) in zip(ingest, tasks):  # every step of a run in the process that took it
        steps = [e for e in r["events"] if e["kind"] == "STEP_START"]
        assert sorted(e["step"] for e in steps) == sorted(STEPS)
        assert {e["pid"] for e in steps} == {task["pid"]}
    # the fleet runs went to a worker too, their steps in its process
    fleet = [r for r in recs.values() if r["job"] == "fleet_job"]
    for r in fleet:
        (task,) = [e for e in r["events"] if e["kind"] == "TASK"]
        steps = [e for e in r["events"] if e["kind"] == "STEP_START"]
        assert {e["step"] for e in steps} == {"wear_trends", "maintenance_alerts", "inspections"}
        assert {e["pid"] for e in steps} == {task["pid"]}


def test_two_ingests_ran_at_once_one_per_worker(scenario):
    ingest = sorted((r["start"], r["end"]) for r in scenario["records"].values() if r["job"] == "ingest_run_job")
    assert len(ingest) == 3
    at_once = max(sum(1 for a, b in ingest if a <= t < b) for t, _ in ingest)
    assert at_once == 2  # two workers of one process each: two runs at a time, never three


def test_a_killed_worker_s_run_is_resumed_elsewhere_and_stored_once(scenario):
    rec = scenario["records"][scenario["killed_run"]]
    victim, hosts = scenario["victim"], scenario["hostnames"]
    other = hosts["w2" if victim == "w1" else "w1"]
    tasks = [e for e in rec["events"] if e["kind"] == "TASK"]
    assert [(t["worker"], t["resumed"]) for t in tasks] == [(hosts[victim], False), (other, True)], tasks
    assert tasks[1]["t"] > scenario["kill_t"]  # redelivered after the kill, not before
    # resumed from the start (the dead worker's results in memory went with it): every step started
    # twice, stored_run succeeded once (the kill came inside it), the others twice
    for step in STEPS:
        kinds = [e["kind"] for e in rec["events"] if e["step"] == step]
        assert kinds.count("STEP_START") == 2, (step, kinds)
        assert kinds.count("STEP_SUCCESS") == (1 if step == "stored_run" else 2), (step, kinds)
    # the other re-processing run waited for the store-writer slot the dead worker held: it was freed
    freed = [e for e in rec["events"] if e["kind"] == "FREED"]
    assert len(freed) == 1 and scenario["kill_t"] < freed[0]["t"] < tasks[1]["t"], freed
    # every step of every other run ran once
    for rid, r in scenario["records"].items():
        if rid == scenario["killed_run"]:
            continue
        for step in {e["step"] for e in r["events"] if e["step"]}:
            kinds = [e["kind"] for e in r["events"] if e["step"] == step]
            assert kinds.count("STEP_START") == kinds.count("STEP_SUCCESS") == 1, (r["job"], step, kinds)
    # one folder per run, nothing half-written left
    assert len(scenario["folders"]) == 3 and not scenario["leftovers"], scenario["folders"]


def test_store_writes_never_overlapped_across_runs(scenario):
    """The pool bore_store (limit 1): one stored_run step at a time across the workers. The killed
    worker's attempt ends at the kill; the run waiting for its slot went in only after it."""
    spans = []
    for rid, r in scenario["records"].items():
        ev = [e for e in r["events"] if e["step"] == "stored_run" and e["kind"] in ("STEP_START", "STEP_SUCCESS")]
        for a, b in zip(ev, ev[1:] + [None]):
            if a["kind"] == "STEP_START":
                spans.append((a["t"], b["t"] if b is not None and b["kind"] == "STEP_SUCCESS" else scenario["kill_t"]))
    spans.sort()
    assert len(spans) == 6  # 3 ingests, 2 re-processings, the killed one's first attempt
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
    # the killed run's resumption began it again: one attempt more than the plain ingest counts
    killed = scenario["records"][scenario["killed_run"]]["partition"]
    assert cat["runs"][killed]["attempts"] == ref_cat["runs"][killed]["attempts"] + 1 == 3
    diff = {(rid, k): (v, ref_cat["runs"][rid][k]) for rid, row in cat["runs"].items() for k, v in row.items()
            if v != ref_cat["runs"][rid][k] and (rid, k) != (killed, "attempts")}
    assert not diff, diff
    assert cat["alerts"] == ref_cat["alerts"]
    assert {r["status"] for r in cat["runs"].values()} == {"ingested"}
    assert sorted(cat["runs"][r]["attempts"] for r in scenario["l01"]) == [2, 3]


def test_nothing_was_pickled_between_steps_and_nothing_survived(scenario):
    assert not list((scenario["home"] / "storage").glob("**/validated_run*"))  # the steps' results stayed in memory
    for pgid in scenario["pgids"]:
        with pytest.raises(ProcessLookupError):
            os.killpg(pgid, 0)
    assert scenario["elapsed_s"] < 300


def test_a_terminated_run_is_stopped_by_its_worker_which_lives_on(scenario):
    t = scenario["terminated"]
    assert scenario["terminate_accepted"] and t["status"] == "CANCELED", t
    assert any("killed the process executing it" in m for m in t["messages"]), t["messages"][-4:]
    assert not any("RUN_SUCCESS" in m or "Finished execution of run" in m for m in t["messages"])
    assert t["s"] < 10  # the worker reads its run's status every second
    assert scenario["after_terminate_ok"]


def test_the_workers_run_the_compose_worker_command(scenario):
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert compose["services"]["worker"]["command"][:len(scenario["worker_cmd"])] == scenario["worker_cmd"]
