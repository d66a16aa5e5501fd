"""Arrow schemas of the store's datasets and the conversion of a run's results into them."""
from __future__ import annotations

from datetime import datetime, timezone

import numpy as np
import pyarrow as pa

from .views import DATASET_COLUMNS, DATASETS, KEYS, arrow_schema  # noqa: F401  (re-exported)

#: The per-run datasets' Arrow schemas (their columns: ``storage.views.DATASET_COLUMNS``).
SCHEMAS: dict[str, pa.Schema] = {name: arrow_schema(cols) for name, cols in DATASET_COLUMNS.items()}


def _keys(n: int, run_id: str, launcher_id: str, shots: int) -> dict:
    # pa.repeat, not pa.array([run_id] * n): a list of n str objects was 9 ms per column for a run's
    # 200,000 deviation cells (0.7 ms)
    return {"run_id": pa.repeat(pa.scalar(run_id, pa.string()), n),
            "launcher_id": pa.repeat(pa.scalar(launcher_id, pa.string()), n),
            "shot_count": pa.array(np.full(n, shots, dtype=np.int64))}


def _table(name: str, cols: dict) -> pa.Table:
    schema = SCHEMAS[name]
    return pa.table({f.name: pa.array(cols[f.name], f.type, from_pandas=True) for f in schema}, schema=schema)


def _finite_or_none(v) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None


def _u95(reg, name: str, n_sk: int) -> np.ndarray:
    """A pose uncertainty column of the registered frames (NaN when not stated), then the skipped."""
    v = getattr(reg, name, None)
    v = np.full(reg.n_frames, np.nan) if v is None else np.asarray(v, float)
    return np.concatenate([v, np.full(n_sk, np.nan)])


def results_to_tables(results, source_path: str, ingested_at: datetime | None = None) -> dict[str, pa.Table]:
    """The store's tables for one run (``pipelines.processing.RunResults``)."""
    run, reg, grid, st, summ = results.run, results.registration, results.grid, results.straightness, results.summary
    q = results.quality
    meta = run.meta
    key = (meta.run_id, meta.launcher_id, meta.shot_count)
    f = run.n_frames
    skipped = run.skipped
    n_all = f + len(skipped)
    # poses: the registered frames, then the skipped ones (pose NaN, status says why)
    sk_frames = np.array([s.frame for s in skipped], dtype=np.int64)
    nan_sk = np.full(len(skipped), np.nan)
    coverage = grid.coverage()
    poses = _keys(n_all, *key)
    poses.update({
        "frame": np.concatenate([run.frame, sk_frames]).astype(np.int32),
        "z_mm": np.concatenate([results.z_mm, nan_sk]),
        "range_mm": np.concatenate([run.range_mm, nan_sk]),
        "roll_rad": np.concatenate([reg.roll_rad, nan_sk]), "tx_mm": np.concatenate([reg.tx_mm, nan_sk]),
        "ty_mm": np.concatenate([reg.ty_mm, nan_sk]), "rms_um": np.concatenate([reg.rms_um, nan_sk]),
        "iterations": np.concatenate([reg.iterations, np.zeros(len(skipped), np.int64)]).astype(np.int32),
        "converged": np.concatenate([reg.converged, np.zeros(len(skipped), bool)]),
        "coarse_roll_rad": np.concatenate([reg.coarse_roll_rad, nan_sk]),
        "coarse_tx_mm": np.concatenate([reg.coarse_tx_mm, nan_sk]),
        "coarse_ty_mm": np.concatenate([reg.coarse_ty_mm, nan_sk]),
        "coarse_ok": np.concatenate([reg.coarse_ok, np.zeros(len(skipped), bool)]),
        "n_points": np.concatenate([run.points.counts, np.zeros(len(skipped), np.int64)]).astype(np.int32),
        "coverage": np.concatenate([coverage, nan_sk]),
        "status": list(reg.status.astype(str)) + [f"skipped: {s.reason}" for s in skipped],
        "noise_um": np.concatenate([q.noise_um, nan_sk]), "pose_jump_um": np.concatenate([q.pose_jump_um, nan_sk]),
        "n_glints": np.concatenate([grid.n_glints, np.zeros(len(skipped), np.int64)]).astype(np.int32),
        **{c: _u95(reg, c, len(skipped)) for c in ("tx_u95_um", "ty_u95_um", "roll_u95_rad", "ty_split_bound_um")},
    })
    regions = np.asarray(grid.bins.regions, dtype=object)
    k = grid.frame_pos.size
    dev = _keys(k, *key)
    dev.update({"frame": run.frame[grid.frame_pos].astype(np.int32), "z_mm": results.z_mm[grid.frame_pos],
                "bin": grid.bin.astype(np.int32), "s_mm": grid.s_mm, "region": regions[grid.region],
                "deviation_um": grid.deviation_um.astype(np.float32), "n_points": grid.n_points.astype(np.int32),
                "segment": grid.segment.astype(np.int32), "spread_um": grid.spread_um.astype(np.float32),
                "trusted": grid.trusted, "event": grid.event, "u95_um": grid.u95_um.astype(np.float32)})
    stt = _keys(f, *key)
    stt.update({"frame": run.frame.astype(np.int32), "z_mm": st.z_mm, "spot_x_mm": run.spot_xy_mm[:, 0],
                "spot_y_mm": run.spot_xy_mm[:, 1], "x_rp_mm": st.x_rp_mm, "y_rp_mm": st.y_rp_mm,
                "side_um": st.side_um, "arch_um": st.arch_um, "side_u95_um": st.side_u95_um,
                "arch_u95_um": st.arch_u95_um})
    r = len(summ.region)
    rs = _keys(r, *key)
    rs.update({"region": list(summ.region), "mean_um": summ.mean_um, "p01_um": summ.p01_um,
               "p99_um": summ.p99_um, "min_um": summ.min_um, "max_um": summ.max_um, "n_cells": summ.n_cells,
               "mean_u95_um": summ.mean_u95_um, "systematic_u95_um": summ.systematic_u95_um,
               "cell_u95_um": summ.cell_u95_um})
    size_tables = _size_tables(results, key)
    now = ingested_at or datetime.now(timezone.utc)
    runs = _keys(1, *key)
    runs.update({
        "started_at": [meta.started_at], "n_frames": [n_all], "profile_name": [run.profile.name],
        "n_frames_total": [run.n_frames_total], "n_frames_skipped": [len(skipped)],
        "n_frames_registered": [int(reg.registered.sum())], "n_points": [run.n_points_total],
        "trolley_id": [meta.trolley.id], "step_mm": [meta.trolley.step_mm],
        "wheelbase_mm": [meta.trolley.wheelbase_mm], "notes": [meta.notes],
        "rms_median_um": [float(np.nanmedian(reg.rms_um)) if reg.registered.any() else None],
        "coverage_median": [float(np.median(coverage))], "bin_mm": [grid.bins.bin_mm],
        "config_hash": [results.config.hash()], "source_path": [source_path], "ingested_at": [now],
        "warnings": ["; ".join(results.warnings)],
        "noise_median_um": [_finite_or_none(np.nanmedian(q.noise_um)) if np.isfinite(q.noise_um).any() else None],
        "pose_jump_p99_um": [_finite_or_none(np.nanpercentile(q.pose_jump_um, 99))
                             if np.isfinite(q.pose_jump_um).any() else None],
        "n_glints": [int(grid.n_glints.sum())], "n_event_cells": [int(grid.event.sum())],
        "n_untrusted_cells": [int((~grid.trusted).sum())],
    })
    return {"runs": _table("runs", runs), "poses": _table("poses", poses), "deviation": _table("deviation", dev),
            "straightness": _table("straightness", stt), "region_summary": _table("region_summary", rs),
            **size_tables}


def _size_tables(results, key) -> dict[str, pa.Table]:
    """``bore_size`` and ``size_summary`` of a run (``analytics.boresize``)."""
    size, summ, run = results.size, results.size_summary, results.run
    lay = size.layout
    measures = np.asarray(lay.measures, dtype=object)
    k = size.frame_pos.size
    bs = _keys(k, *key)
    bs.update({"frame": run.frame[size.frame_pos].astype(np.int32), "z_mm": results.z_mm[size.frame_pos],
               "measure": measures[size.measure] if k else [], "position": size.position.astype(np.int32),
               "position_mm": size.position_mm, "s_mm": lay.s_mm[size.position],
               "s_opposite_mm": lay.s_opposite_mm[size.position], "size_mm": size.size_mm,
               "design_mm": size.design_mm, "size_dev_um": size.size_dev_um.astype(np.float32),
               "n_points": size.n_points.astype(np.int32), "spread_um": size.spread_um.astype(np.float32),
               "noise_um": size.noise_um.astype(np.float32), "trusted": size.trusted, "event": size.event})
    m = len(summ.measure)
    ss = _keys(m, *key)
    ss.update({"measure": list(summ.measure), **{c: getattr(summ, c) for c in (
        "mean_mm", "design_mm", "mean_dev_um", "p05_dev_um", "p50_dev_um", "p95_dev_um", "min_dev_um", "max_dev_um",
        "n_cells")}})
    for side, cell in (("max", summ.max_cell), ("min", summ.min_cell)):
        ss.update({f"{side}_frame": run.frame[size.frame_pos[cell]].astype(np.int32),
                   f"{side}_z_mm": results.z_mm[size.frame_pos[cell]], f"{side}_position_mm": size.position_mm[cell],
                   f"{side}_s_mm": lay.s_mm[size.position[cell]]})
    return {"bore_size": _table("bore_size", bs), "size_summary": _table("size_summary", ss)}
