"""``bore bench fleet``: a fleet-size store synthesised at the grid level (pipelines/bench/fleet_synth.py),
the queries users run on it, and what a launcher's refresh costs against the runs stored
(pipelines/bench/refresh.py)."""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import pyarrow as pa

from analytics.errors import StoreError
from storage.store import Store

from .fleet_synth import FleetSpec, _bins, synth_run_tables, synthesise  # noqa: F401  (re-exported for the tests)
from .targets import BENCH_TARGETS


def storage_per_run(store) -> dict:
    """Bytes on disk per inspection, by dataset (mean over the store's runs)."""
    out: dict[str, float] = {}
    run_ids = store.query("SELECT run_id FROM runs").column(0).to_pylist()
    for run_id in run_ids:
        for f in Path(store.run_paths(run_id)[0]).iterdir():
            out[f.stem] = out.get(f.stem, 0) + f.stat().st_size
    return {k: v / max(len(run_ids), 1) for k, v in out.items()}


QUERIES = {
    # a launcher's wear trend: every inspection's region summary, by shot count
    "launcher_trend": "SELECT shot_count, region, mean_um, p99_um, max_um FROM region_summary "
                      "WHERE launcher_id = ? ORDER BY shot_count, region",
    # the worst locations across the fleet: the 20 cells of largest |deviation| over every run
    "fleet_worst_locations": "SELECT launcher_id, run_id, shot_count, z_mm, s_mm, region, deviation_um "
                             "FROM deviation ORDER BY abs(deviation_um) DESC LIMIT 20",
    # one run's map: the whole deviation grid of one inspection
    "run_map": "SELECT frame, z_mm, bin, s_mm, deviation_um FROM deviation WHERE run_id = ? ORDER BY frame, bin",
}
PARAMS = {"launcher_trend": "launcher", "run_map": "run"}
TARGETS = {"launcher_trend": "fleet_launcher_trend_s", "fleet_worst_locations": "fleet_worst_locations_s",
           "run_map": "fleet_run_map_s"}


def time_queries(store, launcher: str, run: str, repeat: int = 3) -> list[dict]:
    """Each query of QUERIES on a fresh connection over the store's views: best of ``repeat`` (s),
    against its target in ``BENCH_TARGETS``."""
    rows = []
    values = {"launcher": launcher, "run": run}
    for name, sql in QUERIES.items():
        params = [values[PARAMS[name]]] if name in PARAMS else []
        target = BENCH_TARGETS[TARGETS[name]]
        times, n = [], 0
        for _ in range(repeat):
            con = store.connect()
            t0 = time.perf_counter()
            res = con.execute(sql, params).fetchall()
            times.append(time.perf_counter() - t0)
            con.close()
            n = len(res)
        rows.append({"query": name, "rows": n, "best_s": min(times), "worst_s": max(times), "limit_s": target.limit,
                     "ok": target.met(min(times))})
    return rows


def run_fleet_bench(store_dir, scale: float, repeat: int, echo, print_table) -> dict:
    """What ``bore bench fleet`` does; returns the figures (also printed: ``echo`` lines, ``print_table``
    Arrow tables)."""
    spec = FleetSpec().scaled(scale)
    tmp = None
    if store_dir is None:
        tmp = tempfile.mkdtemp(prefix="bore-fleet-")
        store_dir = tmp
    try:
        store = Store(store_dir)
        have = store.query("SELECT count(*) AS n FROM runs").column("n")[0].as_py()
        expected = spec.launchers * spec.inspections
        if have != expected or store.query("SELECT count(*) AS n FROM runs WHERE config_hash <> 'synthetic'"
                                           ).column("n")[0].as_py():
            if have:
                raise StoreError(f"holds {have} runs that are not this fleet ({expected} synthetic runs); "
                                 "name an empty folder or the folder of an earlier `bore bench fleet`",
                                 file=str(store.root))
            echo(f"synthesising {spec.launchers} launchers x {spec.inspections} inspections x {spec.frames} frames "
                 f"into {store.root} ...")
            last = [0.0]

            def progress(i, n):
                if time.perf_counter() - last[0] > 10 or i == n:
                    last[0] = time.perf_counter()
                    echo(f"  {i}/{n} runs")
            syn = synthesise(store, spec, progress)
            echo(f"synthesised {syn['runs']} runs, {syn['cells']:,} deviation cells in {syn['seconds']:.1f} s")
        cells = store.query("SELECT count(*) AS n FROM deviation").column("n")[0].as_py()
        last_run = store.query("SELECT run_id FROM runs WHERE launcher_id = 'L01' ORDER BY shot_count DESC LIMIT 1"
                               ).column("run_id")[0].as_py()
        rows = time_queries(store, "L01", last_run, repeat)
        per_run = storage_per_run(store)
        out = print_table
        echo(f"fleet: {spec.launchers} launchers, {spec.launchers * spec.inspections} inspections, "
             f"{cells:,} deviation cells")
        out(pa.table({"query": [r["query"] for r in rows], "rows": [r["rows"] for r in rows],
                      "best_s": [round(r["best_s"], 4) for r in rows],
                      "worst_s": [round(r["worst_s"], 4) for r in rows],
                      "limit_s": [r["limit_s"] for r in rows], "ok": [r["ok"] for r in rows]}))
        total = sum(per_run.values())
        out(pa.table({"dataset": list(per_run) + ["total"],
                      "bytes_per_inspection": [int(v) for v in per_run.values()] + [int(total)],
                      "MiB_per_inspection": [round(v / 2**20, 3) for v in per_run.values()] + [round(total / 2**20, 3)]}))
        return {"spec": spec, "cells": cells, "queries": rows, "bytes_per_run": per_run}
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
