"""Scoring one processed run of the damage family against its truth (``pipelines.bench.family``).

Scored from the tables the store would hold (``storage.tables.results_to_tables``), so that a column
added later is scored as soon as it exists: ``poses.ty_u95_um``, ``deviation.u95_um``,
``straightness.arch_u95_um`` and a ``bore_size`` dataset give coverage figures (the fraction of
frames / cells whose true error is within the stated 95 % uncertainty) and the size error; absent,
those figures are NaN (printed "-").

``bore_size`` is read in either of two shapes: wide, with ``frame`` and ``x_mm`` + ``height_mm``
(or ``height_um``) and/or ``y_mm`` + ``width_mm`` (``width_um``); or long, with ``frame``, ``kind``
("height"/"width"), ``position_mm`` and ``size_mm`` (``size_um``). Any other shape: NaN.
"""
from __future__ import annotations

import warnings

import numpy as np

from analytics.metrics import pose_errors
from sensors.family import true_bore_size_mm

from .targets import FAMILY_ACCEPTANCE

__all__ = ["score_run", "running_median", "fails_of"]


def _cols(table, *names) -> dict[str, np.ndarray]:
    return {n: table.column(n).to_numpy(zero_copy_only=False) for n in names if n in table.column_names}


def running_median(x: np.ndarray, window: int) -> np.ndarray:
    """Centred running median of ``x`` over ``window`` values (NaN ignored)."""
    x = np.asarray(x, float)
    if x.size == 0:
        return x
    h = window // 2
    # odd reflection at the ends (2 x0 - x_k): a linear trend stays a trend, not frame-to-frame error
    pad = np.pad(x, h, mode="reflect", reflect_type="odd") if x.size > h else np.pad(x, h, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * h + 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN window gives NaN
        return np.nanmedian(win, axis=1)


def _p99(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.percentile(x, 99)) if x.size else float("nan")


def _rms(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")


def _coverage(err, u95) -> float:
    err, u95 = np.abs(np.asarray(err, float)), np.asarray(u95, float)
    ok = np.isfinite(err) & np.isfinite(u95)
    return float(np.mean(err[ok] <= u95[ok])) if ok.any() else float("nan")


def _size_errors_um(sim, tables, frame_to_pos) -> np.ndarray:
    t = tables.get("bore_size")
    if t is None or "frame" not in t.column_names:
        return np.array([])
    c = _cols(t, "frame", "x_mm", "height_mm", "height_um", "y_mm", "width_mm", "width_um", "kind", "measure",
              "position_mm", "size_mm", "size_um", "trusted", "event")
    if "kind" not in c and "measure" in c:          # storage's bore_size: measure = height | width
        c["kind"] = c.pop("measure")
    if "trusted" in c:                             # the cells the figures use: trusted, not events
        use = c.pop("trusted").astype(bool) & ~c.pop("event", np.zeros(len(c["frame"]), bool)).astype(bool)
        c = {k: v[use] for k, v in c.items()}
    pos = frame_to_pos(c["frame"])
    z = sim.truth.z_mm[pos]
    errs = []

    def one(kind, where, value_mm, zz=None):
        zz = z if zz is None else zz
        ok = np.isfinite(value_mm) & np.isfinite(where)
        if ok.any():
            true = true_bore_size_mm(sim.launcher, sim.shots, kind, where[ok], zz[ok])
            errs.append(1000.0 * (value_mm[ok] - true))
    for kind, coord in (("height", "x_mm"), ("width", "y_mm")):
        val = c.get(f"{kind}_mm", c[f"{kind}_um"] / 1000.0 if f"{kind}_um" in c else None)
        if val is not None and coord in c:
            one(kind, c[coord].astype(float), val.astype(float))
    if "kind" in c and "position_mm" in c:
        val = c.get("size_mm", c["size_um"] / 1000.0 if "size_um" in c else None)
        if val is not None:
            for kind in ("height", "width"):
                m = c["kind"].astype(str) == kind
                one(kind, c["position_mm"][m].astype(float), val[m].astype(float), z[m])
    return np.concatenate(errs) if errs else np.array([])


def score_run(sim, results, tables, checks, unworn: bool) -> dict:
    """The figures of one run (a dict of floats, bools and text) against the simulated truth ``sim``."""
    tr = sim.truth
    a = FAMILY_ACCEPTANCE
    sim_frames = np.asarray(sim.frames["frame"])

    def frame_to_pos(frames):
        return np.searchsorted(sim_frames, np.asarray(frames, np.int64))

    p = _cols(tables["poses"], "frame", "roll_rad", "tx_mm", "ty_mm", "ty_u95_um")
    ok = np.isfinite(p["roll_rad"]) & np.isfinite(p["tx_mm"]) & np.isfinite(p["ty_mm"])
    order = np.argsort(p["frame"][ok], kind="stable")
    fr = p["frame"][ok][order]
    pos = frame_to_pos(fr)
    roll, tx, ty = (p[k][ok][order] for k in ("roll_rad", "tx_mm", "ty_mm"))
    _, roll_err, pose = pose_errors(roll, tx, ty, tr.roll_rad[pos], tr.tx_mm[pos], tr.ty_mm[pos])
    tx_err = 1000.0 * (tx - tr.tx_mm[pos])
    ty_err = 1000.0 * (ty - tr.ty_mm[pos])
    ty_hf = ty_err - running_median(ty_err, a.ty_hf_window_frames)
    out = {"pose_p99_um": _p99(pose), "pose_max_um": float(np.max(pose)) if pose.size else float("nan"), "tx_p99_um": _p99(np.abs(tx_err)), "roll_p99_mrad": _p99(roll_err),
           "ty_hf_p99_um": _p99(np.abs(ty_hf)), "ty_bias_um": float(np.median(ty_err)) if ty_err.size else float("nan"),
           "ty_p99_um": _p99(np.abs(ty_err))}
    out["ty_coverage"] = _coverage(ty_err, p["ty_u95_um"][ok][order]) if "ty_u95_um" in p else float("nan")

    # deviation: every trusted cell, off the foreign body's edges (as bore bench accuracy)
    d = _cols(tables["deviation"], "frame", "bin", "deviation_um", "trusted", "region", "u95_um")
    bins = results.grid.bins
    truth = sim.truth_grid_um(bins.centres_mm, bins.width_mm)
    dpos = frame_to_pos(d["frame"])
    err = d["deviation_um"].astype(float) - truth[dpos, d["bin"]]
    use = d["trusted"].astype(bool) & np.isfinite(err)
    fb = tr.foreign_body
    fb_min = fb_max = float("nan")
    if fb is not None:
        s, z = bins.centres_mm[d["bin"]], tr.z_mm[dpos]
        step = sim.scan.step_mm
        edge = fb.covers(s, z, 2.0, 2 * step) & ~fb.covers(s, z, -2.0, -2 * step)
        inside = fb.covers(s, z, -1.0, -1.0) & use
        use &= ~edge
        if inside.any():
            fb_min, fb_max = float(d["deviation_um"][inside].min()), float(d["deviation_um"][inside].max())
    ins = use & (np.char.find(d["region"].astype(str), "insulator") >= 0)
    out.update({"grid_p99_um": _p99(np.abs(err[use])), "insulator_p99_um": _p99(np.abs(err[ins])),
                "fb_min_um": fb_min, "fb_max_um": fb_max,
                "cell_coverage": _coverage(err[use], d["u95_um"][use]) if "u95_um" in d else float("nan")})

    st = _cols(tables["straightness"], "frame", "side_um", "arch_um", "arch_u95_um")
    spos = frame_to_pos(st["frame"])
    out["side_rms_um"] = _rms(st["side_um"] - tr.side_um[spos])
    out["arch_rms_um"] = _rms(st["arch_um"] - tr.arch_um[spos])
    out["arch_coverage"] = (_coverage(st["arch_um"] - tr.arch_um[spos], st["arch_u95_um"])
                            if "arch_u95_um" in st else float("nan"))
    size = _size_errors_um(sim, tables, frame_to_pos)
    out["size_p99_um"] = _p99(np.abs(size)) if size.size else float("nan")

    failed = [c.name for c in checks if c.verdict == "fail"]
    out["blocking_ok"] = not failed
    out["failed_checks"] = ",".join(failed)
    out["unworn"] = bool(unworn)
    out["fails"], out["missing"] = fails_of(out, fb is not None)
    return out


def fails_of(row: dict, has_fb: bool) -> tuple[str, str]:
    """(the item-4 targets ``row`` exceeds, the targets it cannot be judged on: the figure is absent),
    each a comma-separated list of short names."""
    a = FAMILY_ACCEPTANCE
    fails, missing = [], []

    def over(name, value, limit):
        if value != value:
            missing.append(name)
        elif value > limit:
            fails.append(name)
    if not row["blocking_ok"]:
        fails.append("refused")
    over("tx", row["tx_p99_um"], a.tx_p99_um)
    over("roll", row["roll_p99_mrad"], a.roll_p99_mrad)
    over("ty-hf", row["ty_hf_p99_um"], a.ty_hf_p99_um)
    over("side", row["side_rms_um"], a.side_rms_um)
    over("ins", row["insulator_p99_um"], a.insulator_p99_um)
    over("size", row["size_p99_um"], a.size_p99_um)
    if row["unworn"]:
        over("pose", row["pose_p99_um"], a.pose_p99_um)
        over("dev", row["grid_p99_um"], a.grid_p99_um)
        over("arch", row["arch_rms_um"], a.arch_rms_um)
    else:
        for name, key in (("ty-cov", "ty_coverage"), ("cell-cov", "cell_coverage"), ("arch-cov", "arch_coverage")):
            v = row[key]
            if v != v:
                missing.append(name)
            elif v < a.min_coverage:
                fails.append(name)
    if has_fb:
        lo, hi = a.foreign_body_um - a.foreign_body_tol_um, a.foreign_body_um + a.foreign_body_tol_um
        if row["fb_min_um"] != row["fb_min_um"]:
            fails.append("fb")
        elif not (lo <= row["fb_min_um"] and row["fb_max_um"] <= hi):
            fails.append("fb")
    return ",".join(fails), ",".join(missing)
