"""The fleet refresh's cost per new run against the runs stored (issue 22, item 2), for ``bore bench
fleet``: a launcher with N-1 runs (synthesised at the grid level, pipelines/bench/fleet_synth.py) is
refreshed once; then run N is stored and its refresh is timed (``freshness.refresh_one``: lease,
state, incremental recompute, commits), beside the recompute of the same N runs from scratch alone
(``compute_launcher`` without a carry, nothing written). The
same for one launcher among many. The reference is a plain ingest of one simulated run of the same
size (in this process, after a warm-up, without the refresh): the target is a new run's refresh
<= 2x that ingest, flat in N.
"""
from __future__ import annotations

import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from storage.store import Store

from .fleet_synth import FleetSpec, _bins, synth_run

__all__ = ["reference_ingest_s", "refresh_case", "run_refresh_bench"]


def reference_ingest_s(frames: int, points: int = 2000) -> float:
    """Wall s of a plain ingest (validate, process, store, catalog; no refresh) of one simulated run,
    the second of two (the first loads the kernels)."""
    from pipelines import service
    from sensors.simulator import save_run
    from storage.catalog import Catalog

    from ._common import simulated

    tmp = Path(tempfile.mkdtemp(prefix="bore-refresh-ref-"))
    try:
        run = save_run(simulated(frames, points), tmp / "L01-000300-a")
        store, catalog = Store(tmp / "store"), Catalog(store_root=tmp / "store")
        service.ingest_run(run, store, catalog)
        t0 = time.perf_counter()
        rep = service.ingest_run(run, store, catalog)
        if not rep.ok:
            raise RuntimeError(f"the reference ingest failed: {rep.reason}")
        return time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def refresh_case(n_runs: int, launchers: int, frames: int, limits) -> dict:
    """One row: ``launchers`` launchers of ``n_runs - 1`` runs, each refreshed; then run ``n_runs`` of
    launcher L01 stored and refreshed (timed), and the same refresh from scratch (timed)."""
    from pipelines import freshness
    from pipelines.fleet import compute_launcher

    spec = FleetSpec(launchers=launchers, inspections=n_runs, frames=frames, shots_per_inspection=300,
                     events_from=n_runs // 2)
    bp = _bins()
    tmp = tempfile.mkdtemp(prefix="bore-refresh-")
    try:
        store = Store(tmp)
        t0 = time.perf_counter()
        store.write_runs(synth_run(spec, li, k, np.random.default_rng([li, k]), bp)
                         for li in range(launchers) for k in range(n_runs - 1))
        synth_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        for li in range(launchers):
            freshness.refresh_one(store, f"L{li + 1:02d}", limits)
        prime_s = time.perf_counter() - t0
        store.write_run(*synth_run(spec, 0, n_runs - 1, np.random.default_rng([0, n_runs - 1]), bp))
        t0 = time.perf_counter()
        counts = freshness.refresh_one(store, "L01", limits)
        new_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        with store.snapshot():
            compute_launcher(store, "L01", limits, previous=None)
        full_s = time.perf_counter() - t0
        return {"launchers": launchers, "runs_of_launcher": n_runs, "runs_stored": launchers * (n_runs - 1) + 1,
                "new_run_refresh_s": new_s, "runs_read": counts["runs_read"], "scratch_compute_s": full_s,
                "synthesis_s": synth_s, "priming_s": prime_s}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def run_refresh_bench(runs: list[int], launchers: int, frames: int, reference: bool, echo, print_table) -> dict:
    """What ``bore bench fleet`` prints about refreshes; returns the rows (and the reference)."""
    import pyarrow as pa

    from pipelines.fleet import load_limits

    limits = load_limits(Path(tempfile.gettempdir()) / "no-store")
    cases = [(n, 1) for n in runs] + ([(3, launchers)] if launchers > 1 else [])
    ref = None
    if reference:
        echo(f"refresh: the reference, a plain ingest of one {frames}-frame run ...")
        ref = reference_ingest_s(frames)
    rows = []
    for n, lc in cases:
        echo(f"refresh: {lc} launcher(s) x {n} runs of {frames} frames ...")
        rows.append(refresh_case(n, lc, frames, limits))
    cols = ["launchers", "runs_of_launcher", "runs_stored", "new_run_refresh_s", "runs_read", "scratch_compute_s"]
    table = {c: [r[c] if not isinstance(r[c], float) else round(r[c], 3) for r in rows] for c in cols}
    if ref is not None:
        table["x_ingest"] = [round(r["new_run_refresh_s"] / ref, 3) for r in rows]
        table["ok"] = [r["new_run_refresh_s"] <= 2 * ref for r in rows]
        echo(f"refresh after one new run against the runs stored (reference: a plain ingest of the run, "
             f"{ref:.2f} s; target new_run_refresh_s <= 2 x ingest; scratch_compute_s: the same runs "
             "recomputed from scratch, nothing written):")
    print_table(pa.table(table))
    return {"reference_ingest_s": ref, "rows": rows}
