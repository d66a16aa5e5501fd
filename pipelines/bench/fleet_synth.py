"""The fleet ``bore bench fleet`` and ``bore bench refresh`` time, synthesised at the grid level.

The synthesis skips the trolley and the registration: it writes, for every launcher and inspection,
the five datasets of a real ingest with the SAME schemas (``storage.tables.SCHEMAS``) and the run's
design profile, in the SAME layout (``BoreStore.write_runs``), so the timed queries and refreshes go
through the store's real views and files.

Deviation model per launcher (um, + = wear): rail wear growing with shot count since the last
maintenance (``rate_um_per_shot`` drawn per launcher, larger near the breech; ``maintained_at``: the
inspection at which the rails were re-profiled), a few pits that deepen with shots, deposits on the
insulators, Gaussian noise of ``noise_um``, and from inspection ``events_from`` on a foreign body on
an insulator (cells flagged as an event, as ``analytics.events.flag_events`` flags them; left out of
the region summaries). Every inspection has ``frames`` frames of the launcher's bore at ``step_mm``
and one cell per contour bin of the design profile (1 mm bins: ~250 for the example profile).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from datetime import datetime, timedelta, timezone

import numpy as np
import pyarrow as pa

from analytics.deviation import ContourBins
from sensors.runformat import default_profile_path, load_profile
from storage.tables import SCHEMAS, _keys, _table

__all__ = ["FleetSpec", "synth_run_tables", "synth_run", "synthesise"]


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
    maintained_at: int | None = None   # the inspection at which the rails were re-profiled (wear from 0)
    events_from: int | None = None     # the first inspection with a foreign body on an insulator
    pit_um_per_shot: tuple[float, float] = (0.05, 0.2)  # how fast the pits deepen (drawn per pit)

    def scaled(self, scale: float) -> "FleetSpec":
        """A smaller (or larger) fleet: launchers and frames scaled by ``sqrt(scale)`` each."""
        f = max(float(scale), 1e-6) ** 0.5
        return replace(self, launchers=max(1, round(self.launchers * f)), frames=max(2, round(self.frames * f)))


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
    maintained = spec.maintained_at is not None and k >= spec.maintained_at
    worn = shots - (spec.maintained_at + 1) * spec.shots_per_inspection if maintained else shots
    wear = rate * worn * along[:, None] * rail[None, :]
    deposit = (~rail)[None, :] * lrng.uniform(-8, -2) * np.minimum(shots / 2000, 1.0)
    dev = (wear + deposit + rng.normal(0, spec.noise_um, (nf, nb))).astype(np.float32)
    n_pits = 3
    pf, pb = lrng.integers(0, nf, n_pits), lrng.integers(0, nb, n_pits)
    dev[pf, pb] += (lrng.uniform(*spec.pit_um_per_shot, n_pits) * worn).astype(np.float32)
    event = np.zeros((nf, nb), bool)
    if spec.events_from is not None and k >= spec.events_from and nf >= 8:
        ins = np.flatnonzero(~rail)
        f0, b0 = int(lrng.integers(2, nf - 6)), int(ins[len(ins) // 4])
        event[f0:f0 + 4, b0:b0 + 3] = True
        dev[event] = np.float32(-3000.0)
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
              "trusted": np.ones(n, bool), "event": event.ravel(),
              "u95_um": pa.nulls(n, pa.float32())})  # the synthetic fleet states no uncertainty
    p = _keys(nf, *key)
    zeros = np.zeros(nf)
    p.update({"frame": np.arange(nf, dtype=np.int32), "z_mm": z, "range_mm": z + 500.0,
              "roll_rad": rng.normal(0, 0.02, nf), "tx_mm": rng.normal(0, 0.5, nf), "ty_mm": rng.normal(0, 0.5, nf),
              "rms_um": np.abs(rng.normal(8, 1, nf)), "iterations": np.full(nf, 6, np.int32),
              "converged": np.ones(nf, bool), "coarse_roll_rad": zeros, "coarse_tx_mm": zeros, "coarse_ty_mm": zeros,
              "coarse_ok": np.ones(nf, bool), "n_points": np.full(nf, 2000, np.int32), "coverage": np.full(nf, 0.9),
              "status": ["ok"] * nf, "noise_um": np.full(nf, 8.0), "pose_jump_um": np.abs(rng.normal(3, 1, nf)),
              "n_glints": np.full(nf, 16, np.int32),
              **{c: np.full(nf, np.nan) for c in ("tx_u95_um", "ty_u95_um", "roll_u95_rad", "ty_split_bound_um")}})
    s = _keys(nf, *key)
    bow = lrng.uniform(-40, 40) * np.sin(np.pi * z / max(z[-1], 1.0))
    s.update({"frame": np.arange(nf, dtype=np.int32), "z_mm": z, "spot_x_mm": rng.normal(0, 0.01, nf),
              "spot_y_mm": rng.normal(0, 0.01, nf), "x_rp_mm": zeros, "y_rp_mm": zeros, "side_um": bow,
              "arch_um": 0.5 * bow, "side_u95_um": np.full(nf, np.nan), "arch_u95_um": np.full(nf, np.nan)})
    reg_idx = np.tile(bins.region, nf)
    flat = dev.ravel().astype(float)
    names, mean, p01, p99, lo, hi, cnt = [], [], [], [], [], [], []
    for i, name in enumerate(bins.regions):
        v = flat[(reg_idx == i) & ~event.ravel()]
        names.append(name)
        mean.append(v.mean()); p01.append(np.percentile(v, 1)); p99.append(np.percentile(v, 99))  # noqa: E702
        lo.append(v.min()); hi.append(v.max()); cnt.append(v.size)  # noqa: E702
    r = _keys(len(names), *key)
    r.update({"region": names, "mean_um": mean, "p01_um": p01, "p99_um": p99, "min_um": lo, "max_um": hi,
              "n_cells": cnt, **{c: np.full(len(names), np.nan) for c in ("mean_u95_um", "systematic_u95_um",
                                                                           "cell_u95_um")}})
    started = datetime(2026, 1, 1, tzinfo=timezone.utc) + timedelta(days=7 * k, hours=li)
    runs = _keys(1, *key)
    runs.update({"started_at": [started], "n_frames": [nf], "profile_name": [profile.name], "n_frames_total": [nf],
                 "n_frames_skipped": [0], "n_frames_registered": [nf], "n_points": [2000 * nf],
                 "trolley_id": ["T-synth"], "step_mm": [spec.step_mm], "wheelbase_mm": [300.0],
                 "notes": ["synthesised by bore bench fleet"], "rms_median_um": [8.0], "coverage_median": [0.9],
                 "bin_mm": [1.0], "config_hash": ["synthetic"], "source_path": ["synthetic"],
                 "ingested_at": [datetime.now(timezone.utc)], "warnings": [""], "noise_median_um": [8.0],
                 "pose_jump_p99_um": [6.0], "n_glints": [16 * nf], "n_event_cells": [int(event.sum())],
                 "n_untrusted_cells": [0]})
    dev_tab = pa.table({f.name: (d[f.name] if isinstance(d[f.name], pa.Array) else pa.array(d[f.name], f.type))
                        for f in SCHEMAS["deviation"]}, schema=SCHEMAS["deviation"])
    return {"runs": _table("runs", runs), "poses": _table("poses", p), "deviation": dev_tab,
            "straightness": _table("straightness", s), "region_summary": _table("region_summary", r),
            **{name: SCHEMAS[name].empty_table() for name in ("bore_size", "size_summary")}}  # no sizes synthesised


def synth_run(spec: FleetSpec, li: int, k: int, rng: np.random.Generator, bins_profile=None) -> tuple:
    """Inspection ``k`` of launcher ``li`` as ``BoreStore.write_run`` takes it: (run_id, launcher_id,
    shot_count, tables, files), the files being its configuration and design profile."""
    profile, bins = bins_profile or _bins()
    tables = synth_run_tables(spec, li, k, bins, profile, rng)
    meta = tables["runs"].slice(0, 1).to_pylist()[0]
    files = {"config.json": (json.dumps({"config": "synthetic", "config_hash": "synthetic"}) + "\n").encode(),
             "profile.json": (json.dumps(profile.to_dict(), indent=2) + "\n").encode()}
    return meta["run_id"], meta["launcher_id"], meta["shot_count"], tables, files


def synthesise(store, spec: FleetSpec, progress=None) -> dict:
    """Write the fleet into ``store`` run by run, committed once at the end (``BoreStore.write_runs``)."""
    bp = _bins()
    rng = np.random.default_rng(spec.seed)
    t0 = time.perf_counter()
    totals = {"cells": 0, "runs": 0}

    def runs():
        for li in range(spec.launchers):
            for k in range(spec.inspections):
                run = synth_run(spec, li, k, rng, bp)
                yield run
                totals["cells"] += run[3]["deviation"].num_rows
                totals["runs"] += 1
                if progress:
                    progress(totals["runs"], spec.launchers * spec.inspections)
    store.write_runs(runs())
    return {"runs": totals["runs"], "cells": totals["cells"], "n_bins": bp[1].n_bins,
            "seconds": time.perf_counter() - t0}
