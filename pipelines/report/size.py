"""The report's section on the bore's size: height (rail to rail) and width (insulator to insulator)
against the design, per inspection (the ``size_summary`` view), their trends and limits (region
``bore``, ``analytics.boresize.SIZE_METRICS``), and the latest inspection's height and width along
the contour position (the ``bore_height`` / ``bore_width`` views). These figures need no pose: they
hold where the split of the wear between the two rails is uncertain."""
from __future__ import annotations

import numpy as np

from analytics.boresize import SIZE_METRICS

from .html import esc, level_text, table
from .trends import trend_plot

__all__ = ["size_section"]


def _profile_table(q, run_id: str) -> str:
    """The latest run's median size change per position, every 5th position, per measure."""
    rows = q("SELECT measure, position_mm, median(size_dev_um) AS dev_um, median(size_mm) AS size_mm, "
             "any_value(design_mm) AS design_mm, count(*) AS n_frames FROM bore_size "
             "WHERE launcher_id = ? AND run_id = ? AND trusted AND NOT event GROUP BY measure, position, position_mm "
             "ORDER BY measure, position", run_id)
    out = []
    for measure in ("height", "width"):
        r = [x for x in rows if x["measure"] == measure]
        if not r:
            continue
        axis = "x_mm" if measure == "height" else "y_mm"
        pick = r[::5] + ([r[-1]] if (len(r) - 1) % 5 else [])
        pick = [dict(p, pos=p["position_mm"]) for p in pick]
        out.append(f"<p><b>{measure}</b> along {axis[0]} (median over the run's frames):</p>")
        out.append(table(pick, [("pos", axis, 1), ("design_mm", f"design {measure}_mm", 3),
                                ("size_mm", f"{measure}_mm", 3), ("dev_um", f"{measure}_dev_um", 0),
                                ("n_frames", "frames", 0)]))
    return "".join(out)


def size_section(q, tmap: dict, plan_rows: list[dict], limits, current: float, latest_run_id: str) -> str:
    """HTML of the section (``q(sql, *extra)``: the report's query, the launcher bound first)."""
    summ = q("SELECT run_id, shot_count, measure, mean_mm, design_mm, mean_dev_um, p05_dev_um, p50_dev_um, "
             "p95_dev_um, min_dev_um, max_dev_um, n_cells FROM size_summary WHERE launcher_id = ? "
             "ORDER BY shot_count, run_id, measure")
    if not summ:
        return ("<p class='note'>No bore size for this launcher's inspections (they were stored before the "
                "sizes were computed; ingest them again to get them).</p>")
    out = ["<p class='note'>The bore's <b>height</b> (rail to rail, along y at the same x) and <b>width</b> "
           "(insulator to insulator, along x at the same y) against the design, from every frame's points in their "
           "registered roll and offset across (analytics/boresize.py). They do not depend on the vertical (for the "
           "width: horizontal) offset, so they hold where the split of the wear between the two rails is not "
           "determined. <i>change</i>: 95th percentile of the change over the run's cells (opened by wear); "
           "<i>p05</i>: 5th percentile (closed by deposits); events (foreign bodies, lumps) left out.</p>"]
    latest = [s for s in summ if s["run_id"] == latest_run_id]
    out.append(table(latest, [("measure", "measure", None), ("design_mm", "design mm", 3), ("mean_mm", "mean mm", 3),
                              ("mean_dev_um", "mean change um", 0), ("p05_dev_um", "p05 um", 0),
                              ("p50_dev_um", "median um", 0), ("p95_dev_um", "p95 um", 0), ("n_cells", "cells", 0)]))
    plans = {(p["region"], p["metric"]): p for p in plan_rows}
    plots, rows = [], []
    for metric, (measure, col) in SIZE_METRICS.items():
        hist = [s for s in summ if s["measure"] == measure]
        lv = limits.levels_for("bore", metric) if limits else None
        t = tmap.get(("bore", metric))
        if t is not None:
            rows.append(t)
        if not hist or (lv is None and col != "p95_dev_um"):
            continue  # plotted: every metric with limits, and the change of each measure
        x = np.array([s["shot_count"] for s in hist], float)
        y = np.array([np.nan if s[col] is None else s[col] for s in hist], float)
        p = plans.get(("bore", metric))
        title = f"bore {metric}: {level_text(p['level']) if p else 'no limits'}"
        plots.append(trend_plot(x, y, t, p, lv, title, current))
    out.append("<div class='grid2'>" + "".join(plots) + "</div>")
    if rows:
        out.append(table(rows, [("metric", "metric", None), ("rate_um_per_shot", "rate um/shot", 4),
                                ("rate_low_um_per_shot", "low", 4), ("rate_high_um_per_shot", "high", 4),
                                ("n_runs", "runs", 0), ("latest_value_um", "latest um", 1),
                                ("threshold_um", "limit um", 0), ("forecast_shot_count", "limit at shots", 0),
                                ("status", "status", None)]))
    out.append(_profile_table(q, latest_run_id))
    out.append(f"<p class='note'>Per cell: views <code>bore_height</code>, <code>bore_width</code> (run "
               f"{esc(latest_run_id)} above); per run: <code>size_summary</code>; limits: <code>[size]</code> of the "
               "limits file.</p>")
    return "\n".join(out)
