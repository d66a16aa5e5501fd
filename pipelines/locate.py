"""Where alerts and findings are in the bore: the ``storage.fleet.LOCATION`` columns (run, frame,
z_mm, s_mm, region) filled in from the stored runs.

- A region's alert (``p99_um``, ``mean_um``, ``max_um``, their rates): the cell of the region with
  the largest deviation in the alert's latest run; ``min_um`` / ``p01_um`` (deposit): the lowest.
- A straightness alert (region ``bore``): the frame of the largest ``|side_um|`` (``|arch_um|``) of
  the run; ``s_mm`` is null (the whole cross-section).
- A bore size alert (region ``bore``, ``height_*`` / ``width_*``, ``analytics.boresize.SIZE_METRICS``):
  the cell of the run's largest ``size_dev_um`` (``*_p05_change_um``: the smallest), ``s_mm`` on the
  upper rail (height) or the right insulator (width).
- A finding: its peak (``z_peak_mm``, ``s_peak_mm``) and the run's frame nearest to it.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["locate_alerts", "locate_findings", "locate_alerts_with", "nearest_frame", "place_findings"]

LOW_METRICS = ("min_um", "p01_um")


def _base(metric: str) -> str:
    return metric.partition("_rate_vs_")[0]


def locate_alerts(store, rows: list[dict]) -> list[dict]:
    """``rows`` (alert dicts with run_id, region, metric) with ``frame``, ``z_mm``, ``s_mm`` set."""
    runs = sorted({r["run_id"] for r in rows if r.get("run_id")})
    if not runs:
        return rows
    # ties go to the first cell in (frame, bin) order, the first of equals as the refresh's carry
    # keeps it (fleet_quality._extremes): DuckDB's arg_max/arg_min pick any of equal values, which one
    # depending on how its threads split the scan
    hi, lo = "ORDER BY deviation_um DESC, frame, bin", "ORDER BY deviation_um, frame, bin"
    cells = {(c["run_id"], c["region"]): c for c in store.query(
        f"SELECT run_id, region, first(frame {hi}) AS hi_frame, first(z_mm {hi}) AS hi_z, first(s_mm {hi}) AS hi_s, "
        f"first(frame {lo}) AS lo_frame, first(z_mm {lo}) AS lo_z, first(s_mm {lo}) AS lo_s "
        "FROM deviation WHERE list_contains(?, run_id) AND isfinite(deviation_um) GROUP BY run_id, region",
        [runs]).to_pylist()}
    side, arch = "ORDER BY abs(side_um) DESC, frame", "ORDER BY abs(arch_um) DESC, frame"
    bows = {b["run_id"]: b for b in store.query(
        f"SELECT run_id, first(frame {side}) AS side_frame, first(z_mm {side}) AS side_z, "
        f"first(frame {arch}) AS arch_frame, first(z_mm {arch}) AS arch_z "
        "FROM straightness WHERE list_contains(?, run_id) AND isfinite(side_um) AND isfinite(arch_um) "
        "GROUP BY run_id", [runs]).to_pylist()}
    out = []
    for r in rows:
        loc = {"frame": None, "z_mm": None, "s_mm": None}
        if r["region"] == "bore" and _is_size(r["metric"]):
            pass  # the refresh places these (locate_alerts_with)
        elif r["region"] == "bore":
            b = bows.get(r["run_id"])
            axis = "arch" if "arch" in r["metric"] else "side"
            if b is not None:
                loc = {"frame": b[f"{axis}_frame"], "z_mm": b[f"{axis}_z"], "s_mm": None}
        else:
            c = cells.get((r["run_id"], r["region"]))
            side = "lo" if _base(r["metric"]) in LOW_METRICS else "hi"
            if c is not None:
                loc = {"frame": c[f"{side}_frame"], "z_mm": c[f"{side}_z"], "s_mm": c[f"{side}_s"]}
        out.append(dict(r, **loc))
    return out


def locate_findings(store, rows: list[dict]) -> list[dict]:
    """``rows`` (finding dicts with run_id, z_peak_mm, s_peak_mm) with the location columns set."""
    runs = sorted({r["run_id"] for r in rows})
    if not runs:
        return rows
    poses = store.query("SELECT run_id, frame, z_mm FROM poses WHERE list_contains(?, run_id) AND isfinite(z_mm) "
                        "ORDER BY run_id, frame", [runs]).to_pydict()  # the first of equally near frames: the lowest
    by_run: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    rid = np.asarray(poses["run_id"], dtype=object)
    for r in runs:
        m = rid == r
        by_run[r] = (np.asarray(poses["frame"])[m], np.asarray(poses["z_mm"], float)[m])
    out = []
    for f in rows:
        frames, z = by_run.get(f["run_id"], (np.array([]), np.array([])))
        zp = f["z_peak_mm"]
        frame = int(frames[np.argmin(np.abs(z - zp))]) if z.size and zp is not None and math.isfinite(zp) else None
        out.append(dict(f, frame=frame, z_mm=zp, s_mm=f["s_peak_mm"]))
    return out


def _is_size(metric: str) -> bool:
    return metric.startswith(("height_", "width_"))


def locate_alerts_with(rows: list[dict], extremes: dict, bows: dict, sizes: dict | None = None) -> list[dict]:
    """:func:`locate_alerts` from what the refresh keeps per run (pipelines/fleet_carry.py):
    ``extremes[run_id][region]`` the (frame, z, s) of its largest then smallest cell, ``bows[run_id]``
    the (frame, z) of its largest ``|side_um|`` then ``|arch_um|``, ``sizes[run_id][metric]`` the
    (frame, z, s) of a size metric's extreme cell."""
    out = []
    for r in rows:
        loc = {"frame": None, "z_mm": None, "s_mm": None}
        if r["region"] == "bore" and _is_size(r["metric"]):
            c = ((sizes or {}).get(r["run_id"]) or {}).get(_base(r["metric"]))
            if c is not None:
                loc = {"frame": c[0], "z_mm": c[1], "s_mm": c[2]}
        elif r["region"] == "bore":
            b = bows.get(r["run_id"])
            if b is not None:
                i = 2 if "arch" in r["metric"] else 0
                loc = {"frame": b[i], "z_mm": b[i + 1], "s_mm": None}
        else:
            c = (extremes.get(r["run_id"]) or {}).get(r["region"])
            if c is not None:
                i = 3 if _base(r["metric"]) in LOW_METRICS else 0
                loc = {"frame": c[i], "z_mm": c[i + 1], "s_mm": c[i + 2]}
        out.append(dict(r, **loc))
    return out


def nearest_frame(frames: np.ndarray, z: np.ndarray, z_mm) -> int | None:
    """The frame whose z is nearest ``z_mm`` (the first of equals); None without frames or a z."""
    if not z.size or z_mm is None or not math.isfinite(z_mm):
        return None
    return int(frames[np.argmin(np.abs(z - z_mm))])


def place_findings(rows: list[dict], frames: np.ndarray, z: np.ndarray) -> list[dict]:
    """Rows of ONE run (finding dicts with z_peak_mm, s_peak_mm) with the location columns set, from
    that run's poses (``frames``, ``z``: the frames with a finite z)."""
    return [dict(f, frame=nearest_frame(frames, z, f["z_peak_mm"]), z_mm=f["z_peak_mm"], s_mm=f["s_peak_mm"])
            for f in rows]
