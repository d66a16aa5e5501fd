"""``bore bench fleet``: a fleet-size store synthesised at the grid level, and the queries users run.

The synthesis skips the trolley and the registration: it writes, for every launcher and inspection,
the five datasets of a real ingest with the SAME schemas (``storage.tables.SCHEMAS``), in the SAME
layout (``Store.write_runs``), so the timed queries go through the store's real DuckDB views.

Deviation model per launcher (um, + = wear): rail wear growing with shot count
(``rate_um_per_shot`` drawn per launcher, larger near the breech), a few pits that deepen with
shots, deposits on the insulators, and Gaussian noise of ``noise_um``. Every inspection has
``frames`` frames of the launcher's bore at ``step_mm`` and one cell per contour bin of the design
profile (1 mm bins: ~250 for the example profile).
"""
from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pyarrow as pa

from analytics.deviation import ContourBins
from analytics.errors import StoreError
from sensors.runformat import default_profile_path, load_profile
from storage.store import Store
from storage.tables import SCHEMAS, _keys, _table

from .targets import BENCH_TARGETS


@dataclass(frozen=True)
class FleetSpec:
    """The fleet to synthesise (defaults: 20 x 25 x 833 x ~250 ~= 100 million deviation cells)."""

    launchers: int = 20
    inspections: int = 25
    frames: int = 833
    step_mm: float = 6.0
    shots_per_inspection: int = 200
    noise_um: float = 3.0
    seed: int = 2026

    def scaled(self, scale: float) -> "FleetSpec":
        """A smaller (or larger) fleet: launchers and frames scaled by ``sqrt(scale)`` each."""
        f = max(float(scale), 1e-6) ** 0.5
        return FleetSpec(max(1, round(self.launchers * f)), self.inspections, max(2, round(self.frames * f)),
                         self.step_mm, self.shots_per_inspection, self.noise_um, self.seed)


def _bins():
    profile = load_profile(default_profile_path())
    return profile, ContourBins.for_profile(profile, 1.0)


def synth_run_tables(spec: FleetSpec, li: int, k: int, bins, profile, rng: np.random.Generator) -> dict[str, pa.Table]:
    """The five datasets of inspection ``k`` of launcher ``li`` (numbers as a real ingest's)."""

    launcher_id = f"L{li + 1:02d}"
    shots = (k + 1) * spec.shots_per_inspection
    run_id = f"{launcher_id}-{shots:06d}-a"
    nf, nb = spec.frames, bins.n_bins
    lrng = np.random.default_rng([spec.seed, li])           # the launcher's own wear (same every run)
    rate = lrng.uniform(0.01, 0.05)                          # um per shot at the breech
    z = np.arange(nf) * spec.step_mm + lrng.uniform(0, spec.step_mm)
    rail = np.isin(np.asarray(bins.regions)[bins.region], [r for r in bins.regions if "rail" in r])
    along = np.exp(-z / (0.6 * max(z[-1], 1.0)))            # wear is largest near the breech
    wear = rate * shots * along[:, None] * rail[None, :]
    deposit = (~rail)[None, :] * lrng.uniform(-8, -2) * np.minimum(shots / 2000, 1.0)
    dev = (wear + deposit + rng.normal(0, spec.noise_um, (nf, nb))).astype(np.float32)
    n_pits = 3
    pf, pb = lrng.integers(0, nf, n_pits), lrng.integers(0, nb, n_pits)
    dev[pf, pb] += (lrng.uniform(0.05, 0.2, n_pits) * shots).astype(np.float32)
    frame = np.repeat(np.arange(nf, dtype=np.int32), nb)
    binn = np.tile(np.arange(nb, dtype=np.int32), nf)
    regions = np.asarray(bins.regions, dtype=object)
    n = nf * nb
    key = (run_id, launcher_id, shots)
    d = _keys(n, *key)
    d.update({"frame": frame, "z_mm": np.repeat(z, nb), "bin": binn, "s_mm": np.tile(bins.centres_mm, nf),
              "region": pa.DictionaryArray.from_arrays(pa.array(np.tile(bins.region, nf).astype(np.int32)),
                                                       pa.array(list(regions))).cast(pa.string()),
              "deviation_um": dev.ravel(), "n_points": rng.integers(3, 12, n).astype(np.int32),
              "segment": np.tile(bins.segment, nf).astype(np.int32), "spread_um": np.full(n, 8.0, np.float32),
              "trusted": np.ones(n, bool), "event": np.zeros(n, bool)})
    p = _keys(nf, *key)
    zeros = np.zeros(nf)
    p.update({"frame": np.arange(nf, dtype=np.int32), "z_mm": z, "range_mm": z + 500.0,
              "roll_rad": rng.normal(0, 0.02, nf), "tx_mm": rng.normal(0, 0.5, nf), "ty_mm": rng.normal(0, 0.5, nf),
              "rms_um": np.abs(rng.normal(8, 1, nf)), "iterations": np.full(nf, 6, np.int32),
              "converged": np.ones(nf, bool), "coarse_roll_rad": zeros, "coarse_tx_mm": zeros, "coarse_ty_mm": zeros,
              "coarse_ok": np.ones(nf, bool), "n_points": np.full(nf, 2000, np.int32), "coverage": np.full(nf, 0.9),
              "status": ["ok"] * nf, "noise_um": np.full(nf, 8.0), "pose_jump_um": np.abs(rng.normal(3, 1, nf)),
              "n_glints": np.full(nf, 16, np.int32)})
    s = _keys(nf, *key)
    bow = lrng.uniform(-40, 40) * np.sin(np.pi * z / max(z[-1], 1.0))
    s.update({"frame": np.arange(nf, dtype=np.int32), "z_mm": z, "spot_x_mm": rng.normal(0, 0.01, nf),
              "spot_y_mm": rng.normal(0, 0.01, nf), "x_rp_mm": zeros, "y_rp_mm": zeros, "side_um": bow,
              "arch_um": 0.5 * bow})
    reg_idx = np.tile(bins.region, nf)
    flat = dev.ravel().astype(float)
    names, mean, p01, p99, lo, hi, cnt = [], [], [], [], [], [], []
    for i, name in enumerate(bins.regions):
        v = flat[reg_idx == i]
        names.append(name)
        mean.append(v.mean()); p01.append(np.percentile(v, 1)); p99.append(np.percentile(v, 99))  # noqa: E702
        lo.append(v.min()); hi.append(v.max()); cnt.append(v.size)  # noqa: E702
    r = _keys(len(names), *key)
    r.update({"region": names, "mean_um": mean, "p01_um": p01, "p99_um": p99, "min_um": lo, "max_um": hi,
              "n_cells": cnt})
    started = datetime(2026, 1, 1, tzinfo=timezone.utc) + timedelta(days=7 * k, hours=li)
    runs = _keys(1, *key)
    runs.update({"started_at": [started], "n_frames": [nf], "profile_name": [profile.name], "n_frames_total": [nf],
                 "n_frames_skipped": [0], "n_frames_registered": [nf], "n_points": [2000 * nf],
                 "trolley_id": ["T-synth"], "step_mm": [spec.step_mm], "wheelbase_mm": [300.0],
                 "notes": ["synthesised by bore bench fleet"], "rms_median_um": [8.0], "coverage_median": [0.9],
                 "bin_mm": [1.0], "config_hash": ["synthetic"], "source_path": ["synthetic"],
                 "ingested_at": [datetime.now(timezone.utc)], "warnings": [""], "noise_median_um": [8.0],
                 "pose_jump_p99_um": [6.0], "n_glints": [16 * nf], "n_event_cells": [0], "n_untrusted_cells": [0]})
    dev_tab = pa.table({f.name: (d[f.name] if isinstance(d[f.name], pa.Array) else pa.array(d[f.name], f.type))
                        for f in SCHEMAS["deviation"]}, schema=SCHEMAS["deviation"])
    return {"runs": _table("runs", runs), "poses": _table("poses", p), "deviation": dev_tab,
            "straightness": _table("straightness", s), "region_summary": _table("region_summary", r)}


def synthesise(store, spec: FleetSpec, progress=None) -> dict:
    """Write the fleet into ``store`` (a ``storage.store.Store``) run by run, with the same Parquet
    settings as ``Store.write_run``, committed once at the end (``Store.write_runs``)."""
    profile, bins = _bins()
    rng = np.random.default_rng(spec.seed)
    t0 = time.perf_counter()
    totals = {"cells": 0, "runs": 0}
    config = (json.dumps({"config": "synthetic", "config_hash": "synthetic"}) + "\n").encode()

    def runs():
        for li in range(spec.launchers):
            for k in range(spec.inspections):
                tables = synth_run_tables(spec, li, k, bins, profile, rng)
                meta = tables["runs"].slice(0, 1).to_pylist()[0]
                yield meta["run_id"], meta["launcher_id"], meta["shot_count"], tables, {"config.json": config}
                totals["cells"] += tables["deviation"].num_rows
                totals["runs"] += 1
                if progress:
                    progress(totals["runs"], spec.launchers * spec.inspections)
    store.write_runs(runs())
    return {"runs": totals["runs"], "cells": totals["cells"], "n_bins": bins.n_bins,
            "seconds": time.perf_counter() - t0}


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
