"""``bore bench campaign --workers 1,2``: a campaign ingested by the Celery deployment.

For each worker count: a loopback Celery deployment (``pipelines.dagster.celery_local``: Debian's
redis-server and PostgreSQL on 127.0.0.1, workers started with docker-compose.yml's worker command,
one run at a time each), a fresh store, catalog and Dagster instance; the campaign's runs all arrive
at once (their ``DONE`` written at t0) and are launched as Dagster runs of ``ingest_run_job``
through the instance (its Celery run launcher sends each to the workers as one task), at most
``concurrent_runs`` at a time (as the deployment's queued run coordinator,
``max_concurrent_runs: 4``); then one ``fleet_job``. Measured:

- runs per minute: runs / (the last run queryable - t0);
- DONE to queryable per run: the catalog's ``finished_at`` (written after the store write, when the
  run is in the views) minus the ``DONE`` file's time, median and max;
- per-run costs from Dagster's event log: worker seconds (the run in the worker, RUN_START to
  RUN_SUCCESS: every step and Dagster's work between them) and the store write (``stored_run``,
  STEP_START to STEP_SUCCESS, serialised by the pool ``bore_store``).

The inbox sensor's tick is not included: runs are launched directly, as the run queue would.
:func:`projection` turns the per-run costs into a fleet's figures on paper.
"""
from __future__ import annotations

import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path
from typing import Callable

from sensors.campaign import simulate_campaign
from sensors.simulator import ScanConfig

FLEET_LAUNCHERS, FLEET_INSPECTIONS = 50, 25


def _campaign(out: Path, runs: int, frames: int, points: int) -> list[Path]:
    """``runs`` runs over launchers of 3 runs each (0, 300, 600 shots), so the fleet job has work."""
    paths: list[Path] = []
    scan = ScanConfig(n_frames=frames, points_per_frame=points)
    for i in range((runs + 2) // 3):
        n = min(3, runs - len(paths))
        paths += simulate_campaign(out, f"C{i + 1:02d}", shots=(0, 300, 600)[:n], scan=scan, seed=i)
    return paths


def _step_spans(instance, run_id: str) -> dict[str, float]:
    """step -> seconds from its (last) STEP_START to its STEP_SUCCESS."""
    start, spans = {}, {}
    for e in instance.all_logs(run_id):
        ev = e.dagster_event
        if ev is None or not ev.step_key:
            continue
        if ev.event_type_value == "STEP_START":
            start[ev.step_key] = e.timestamp
        elif ev.event_type_value == "STEP_SUCCESS" and ev.step_key in start:
            spans[ev.step_key] = e.timestamp - start[ev.step_key]
    return spans


def measure(n_workers: int, sim: list[Path], root: Path, pg_url: str, concurrent_runs: int,
            echo: Callable[[str], None]) -> dict:
    """One campaign with ``n_workers`` workers; the figures of one row."""
    from pipelines.dagster.celery_local import local_cluster
    from pipelines.dagster.fleet_assets import fleet_run_config
    from pipelines.dagster.run_assets import RUNS
    from storage.catalog import Catalog
    from storage.store import Store

    inbox, store_dir = root / "inbox", root / "store"
    paths = [Path(shutil.copytree(p, inbox / p.name)) for p in sim]
    Store(store_dir)
    with local_cluster(root / "cluster", store=str(store_dir), inbox=str(inbox), pg_server_url=pg_url) as cl:
        names = [f"w{i + 1}" for i in range(n_workers)]
        for n in names:
            cl.start_worker(n)
        cl.wait_for_workers(names)
        instance = cl.instance()
        instance.add_dynamic_partitions(RUNS.name, [p.name for p in paths])
        echo(f"  {n_workers} worker(s): {len(paths)} runs arrive")
        t0 = time.time()
        for p in paths:
            os.utime(p / "DONE", (t0, t0))
        pending, active = list(paths), []
        while pending or active:
            done = [a for a in active if cl.finished(a)]
            cl.wait(done)
            active = [a for a in active if a not in done]
            while pending and len(active) < concurrent_runs:
                active.append(cl.launch("ingest_run_job", pending.pop(0).name))
            time.sleep(0.2)
        t_fleet = time.time()
        cl.wait([cl.launch("fleet_job", run_config=fleet_run_config([]))])
        fleet_s = time.time() - t_fleet
        cat = Catalog(cl.env["BORE_CATALOG_URL"])
        rows = {r["run_id"]: r for r in cat.runs()}
        cat.close()
        recs = [r for r in instance.get_run_records() if r.dagster_run.job_name == "ingest_run_job"]
        spans = [_step_spans(instance, r.dagster_run.run_id) for r in recs]
        instance.dispose()
    bad = [rid for rid, r in rows.items() if r["status"] != "ingested"]
    if bad or len(rows) != len(paths):
        raise RuntimeError(f"runs not ingested: {bad or sorted(set(p.name for p in paths) - set(rows))}")
    lag = [rows[p.name]["finished_at"].timestamp() - t0 for p in paths]
    wall = max(lag)
    return {"workers": n_workers, "runs": len(paths), "wall_s": round(wall, 1),
            "runs_per_min": round(len(paths) / wall * 60, 2),
            "done_to_queryable_median_s": round(statistics.median(lag), 1), "done_to_queryable_max_s": round(wall, 1),
            "worker_s_per_run": round(statistics.median(r.end_time - r.start_time for r in recs), 2),
            "store_write_s_per_run": round(statistics.median(s.get("stored_run", 0.0) for s in spans), 2),
            "fleet_job_s": round(fleet_s, 1)}


def projection(row: dict, machines: list[int], cores_per_machine: int,
               runs: int = FLEET_LAUNCHERS * FLEET_INSPECTIONS) -> list[dict]:
    """On paper: ``runs`` runs (50 launchers x 25 inspections) on ``machines`` machines of
    ``cores_per_machine`` worker processes each, from one measured row's per-run costs. Throughput is
    the lesser of the workers' (cores / worker s per run) and the store writer's (1 / store write s,
    the pool ``bore_store`` of one); orchestration, the broker and PostgreSQL are taken as keeping up."""
    w, s = row["worker_s_per_run"], max(row["store_write_s_per_run"], 1e-9)
    out = []
    for m in machines:
        per_min = min(m * cores_per_machine / w, 1.0 / s) * 60
        out.append({"machines": m, "workers": m * cores_per_machine, "runs": runs,
                    "runs_per_min": round(per_min, 1), "campaign_h": round(runs / per_min / 60, 2),
                    "bound_by": "workers" if m * cores_per_machine / w < 1.0 / s else "store writes"})
    return out


def _in_process_write_s(paths: list[Path], root: Path, pg_url: str) -> list[float]:
    """``service.store_run`` timed in this process (the write a plain ``bore ingest`` does): each run
    validated and processed here first, then written to a fresh folder store with its catalog on the
    same PostgreSQL server as the deployment's (a database of its own)."""
    from pipelines import processing, service
    from pipelines.config import PipelineConfig
    from pipelines.dagster.celery_local import create_database
    from storage.catalog import Catalog
    from storage.store import Store

    store = Store(root / "in-process-store")
    cat = Catalog(create_database(pg_url, f"bore_inproc_{os.getpid()}_{time.time_ns() % 10**9}"))
    config, out = PipelineConfig(), []
    try:
        for p in paths:
            t0 = time.perf_counter()
            service.begin(cat, p, config, "cli")
            results = processing.process_run(service.validate(p, config), config)
            t1 = time.perf_counter()
            service.store_run(store, cat, results, p, t0)
            out.append(time.perf_counter() - t1)
    finally:
        cat.close()
    return out


def _against_targets(figures: dict, echo: Callable[[str], None]) -> None:
    from .targets import BENCH_TARGETS

    for name, value in figures.items():
        t = BENCH_TARGETS[name]
        echo(f"  {name} = {value:g} (target {t.text()}): {'met' if t.met(value) else 'NOT met'}")


def run_campaign_bench(workers: list[int], runs: int, frames: int, points: int, concurrent_runs: int,
                       machines: list[int], cores_per_machine: int, echo: Callable[[str], None],
                       print_table: Callable[[list[dict]], None]) -> list[dict]:
    """The scaling table, then the projection from the 1-worker row (the per-run costs unshared)."""
    from pipelines.dagster.celery_local import local_postgres, unavailable

    why = unavailable()
    if why:
        raise RuntimeError(f"cannot start a loopback Celery deployment: {why}")
    root = Path(tempfile.mkdtemp(prefix="bore-campaign-"))
    try:
        echo(f"simulating {runs} runs of {frames} frames x {points} points")
        sim = _campaign(root / "sim", runs, frames, points)
        rows = []
        with local_postgres() as pg_url:
            for n in workers:
                rows.append(measure(n, sim, root / f"w{n}", pg_url, concurrent_runs, echo))
            echo("  references in the same sitting: one plain `bore ingest` process per run, and the store "
                 "write in one process (service.store_run)")
            from .live import _plain_ingest_s

            plain = statistics.median(_plain_ingest_s(sim, root, dict(os.environ)))
            write = statistics.median(_in_process_write_s(sim, root, pg_url))
        base = rows[0]["runs_per_min"]
        for r in rows:
            r["speedup"] = round(r["runs_per_min"] / base, 2)
            r["plain_ingest_s"] = round(plain, 2)
            r["worker_s_over_plain_x"] = round(r["worker_s_per_run"] / plain, 2)
            r["in_process_write_s"] = round(write, 3)
            r["store_write_over_in_process_x"] = round(r["store_write_s_per_run"] / write, 2)
        print_table(rows)
        _against_targets({"celery_worker_s_over_plain_x": rows[0]["worker_s_over_plain_x"],
                          "celery_store_write_over_in_process_x": rows[0]["store_write_over_in_process_x"]}, echo)
        echo(f"Projection on paper (not measured): {FLEET_LAUNCHERS} launchers x {FLEET_INSPECTIONS} inspections "
             f"of {frames} frames, from the {rows[0]['workers']}-worker row's per-run costs "
             f"({rows[0]['worker_s_per_run']} worker s, {rows[0]['store_write_s_per_run']} s store write):")
        print_table(projection(rows[0], machines, cores_per_machine))
        return rows
    finally:
        shutil.rmtree(root, ignore_errors=True)
