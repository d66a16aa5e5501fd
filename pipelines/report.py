"""The maintenance planner's report: one self-contained HTML file per launcher (plots embedded as
base64 PNG, no external resources). Order: open alerts, findings since the last inspection, the
runs, the latest deviation map unrolled over (z, s) with the regions marked, straightness, trends
with limits and forecasts, the wear-rate map, cleared alerts."""
from __future__ import annotations

import base64
import html
import io
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import matplotlib
import numpy as np

matplotlib.use("Agg")  # a headless report writer: never a window; set before pyplot is imported
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from analytics.errors import StoreError  # noqa: E402
from analytics.limits import LEVELS  # noqa: E402
from analytics.wear import fit_trend  # noqa: E402
from analytics.zgrid import resample_z  # noqa: E402
from storage.files import atomic_write_bytes  # noqa: E402

from .fleet import alert_records, grid_step_mm, load_limits  # noqa: E402
from .fleet_quality import run_cells  # noqa: E402

LEVEL_COLOURS = {"watch": "#e6b800", "warning": "#e67300", "limit": "#cc0000"}

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;max-width:1300px}
h1{margin-bottom:0} .sub{color:#666;margin-top:4px}
h2{border-bottom:2px solid #ddd;padding-bottom:4px;margin-top:32px}
table{border-collapse:collapse;margin:8px 0;font-size:13px}
th,td{border:1px solid #ddd;padding:4px 8px;text-align:left;vertical-align:top}
th{background:#f3f3f3} td.num{text-align:right;font-variant-numeric:tabular-nums}
.lvl{color:#fff;font-weight:bold;padding:2px 6px;border-radius:3px;text-transform:uppercase;font-size:12px}
.ok{color:#2a7d2a;font-weight:bold} .note{color:#666;font-size:13px}
.banner{background:#fff4e5;border:1px solid #e6b800;padding:8px 12px;margin:12px 0}
img{max-width:100%;border:1px solid #eee}
"""


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return f'<img alt="plot" src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}">'


def _fmt(v, nd=1) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        if not np.isfinite(v):
            return "open" if v > 0 else ("-" if np.isnan(v) else "open")
        return f"{v:,.{nd}f}"
    return html.escape(str(v))


def _table(rows: list[dict], cols: list[tuple[str, str, int | None]]) -> str:
    """cols: (key, header with unit, decimals or None for text)."""
    if not rows:
        return '<p class="note">none</p>'
    head = "".join(f"<th>{html.escape(h)}</th>" for _, h, _ in cols)
    body = []
    for r in rows:
        cells = []
        for k, _, nd in cols:
            v = r.get(k)
            if k == "level" and v in LEVEL_COLOURS:
                cells.append(f'<td><span class="lvl" style="background:{LEVEL_COLOURS[v]}">{v}</span></td>')
            elif nd is None:
                cells.append(f"<td>{_fmt(v)}</td>")
            else:
                cells.append(f'<td class="num">{_fmt(float(v) if v is not None else None, nd)}</td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def _region_spans(bins):
    """(s_start, s_end, region) of the contiguous region runs along the contour bins."""
    spans, start = [], 0
    reg = bins.region
    for i in range(1, reg.size + 1):
        if i == reg.size or reg[i] != reg[start]:
            spans.append((bins.centres_mm[start] - 0.5 * bins.bin_mm, bins.centres_mm[i - 1] + 0.5 * bins.bin_mm,
                          bins.regions[reg[start]]))
            start = i
    return spans


def _deviation_map(grid, bins, findings, title) -> str:
    d = grid.deviation_um.T  # (B, K): s down, z across
    fin = d[np.isfinite(d)]
    lim = float(np.percentile(np.abs(fin), 99.5)) if fin.size else 1.0
    fig, ax = plt.subplots(figsize=(14, 4.6))
    z = grid.z_mm
    im = ax.imshow(d, aspect="auto", origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest",
                   extent=[z[0] - 0.5 * grid.step_mm, z[-1] + 0.5 * grid.step_mm, 0, bins.n_bins * bins.bin_mm])
    for s0, s1, name in _region_spans(bins):
        ax.axhline(s0, color="k", lw=0.6, ls="--")
        ax.text(z[0], 0.5 * (s0 + s1), f" {name}", va="center", ha="left", fontsize=8,
                bbox=dict(facecolor="white", alpha=0.7, lw=0))
    for f in findings:
        ax.add_patch(Rectangle((f["z_min_mm"], f["s_min_mm"]), f["z_max_mm"] - f["z_min_mm"],
                               f["s_max_mm"] - f["s_min_mm"], fill=False, ec="lime", lw=1.5))
    ax.set_xlabel("z_mm (from the breech datum)")
    ax.set_ylabel("s_mm (along the contour)")
    ax.set_title(title)
    fig.colorbar(im, ax=ax, label="deviation_um (+ wear, - deposit)", pad=0.01)
    return _png(fig)


def _straightness_plot(curves) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(14, 3.6), sharex=True)
    cmap = plt.get_cmap("viridis")
    n = max(len(curves), 1)
    for i, (label, z, side, arch) in enumerate(curves):
        c = cmap(i / max(n - 1, 1))
        axes[0].plot(z, side, color=c, lw=1, label=label)
        axes[1].plot(z, arch, color=c, lw=1, label=label)
    for ax, name in zip(axes, ("side_um (towards +x)", "arch_um (towards +y)")):
        ax.set_xlabel("z_mm")
        ax.set_ylabel(name)
        ax.axhline(0, color="k", lw=0.5)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, ncol=2, loc="best")
    return _png(fig)


def _trend_plot(series, trend, levels, title) -> str:
    x, y = series
    fig, ax = plt.subplots(figsize=(6.6, 3.6))
    ax.plot(x, y, "o", color="#1f77b4", label="inspections")
    start = trend.get("since_maintenance_shot_count") or 0 if trend else 0
    keep = x >= start
    xmax = float(x.max()) if x.size else 1.0
    fc = trend.get("forecast_shot_count") if trend else None
    if fc is not None and np.isfinite(fc):
        xmax = max(xmax, fc * 1.1)
    if trend and trend.get("rate_um_per_shot") is not None and np.isfinite(trend["rate_um_per_shot"]) and keep.sum() >= 2:
        tr = fit_trend(x[keep], y[keep])
        xs = np.linspace(start, xmax, 200)
        ax.plot(xs, tr.predict_um(xs), color="#1f77b4", lw=1, label=f"fit {tr.rate_um_per_shot:.3f} um/shot")
        lo, hi = tr.prediction_band_um(xs)
        if np.isfinite(lo).any():
            ax.fill_between(xs, lo, hi, color="#1f77b4", alpha=0.15, label="90 % prediction band")
    if levels is not None:
        for name, v in zip(LEVELS, levels.as_array()):
            ax.axhline(v, color=LEVEL_COLOURS[name], lw=1, ls="--", label=f"{name} {v:.0f} um")
    if fc is not None and np.isfinite(fc):
        lo_, hi_ = trend["forecast_low_shot_count"], trend["forecast_high_shot_count"]
        hi_plot = hi_ if np.isfinite(hi_) else xmax
        ax.errorbar([fc], [trend["threshold_um"]], xerr=[[fc - lo_], [hi_plot - fc]], fmt="s", color="k",
                    capsize=4, label=f"limit forecast {fc:,.0f} shots")
    # keep the axis on the inspections and the levels (a foreign body's band would flatten the plot)
    ref = np.concatenate([y[np.isfinite(y)], levels.as_array() if levels is not None else []])
    if ref.size:
        lo_y, hi_y = float(ref.min()), float(ref.max())
        pad = 0.1 * (hi_y - lo_y) + 5.0
        ax.set_ylim(lo_y - pad, hi_y + pad)
    ax.set_xlabel("shot_count")
    ax.set_ylabel("um")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _png(fig)


def _rate_map_plot(rows, bins) -> str | None:
    r = [x for x in rows if x["rate_um_per_shot"] is not None and np.isfinite(x["rate_um_per_shot"])]
    if not r:
        return None
    z = np.array([x["z_mm"] for x in r])
    s = np.array([x["s_mm"] for x in r])
    v = np.array([x["rate_um_per_shot"] for x in r])
    zu, zi = np.unique(z, return_inverse=True)
    su, si = np.unique(s, return_inverse=True)
    img = np.full((su.size, zu.size), np.nan)
    img[si, zi] = v
    lim = float(np.percentile(np.abs(v), 99.5))
    fig, ax = plt.subplots(figsize=(14, 4.2))
    im = ax.imshow(img, aspect="auto", origin="lower", cmap="RdBu_r", vmin=-lim, vmax=lim,
                   extent=[zu[0], zu[-1], su[0], su[-1]], interpolation="nearest")
    for s0, s1, name in _region_spans(bins):
        ax.axhline(s0, color="k", lw=0.6, ls="--")
        ax.text(zu[0], 0.5 * (s0 + s1), f" {name}", va="center", fontsize=8, bbox=dict(facecolor="white", alpha=0.7, lw=0))
    ax.set_xlabel("z_mm")
    ax.set_ylabel("s_mm")
    ax.set_title("Wear rate per cell since the last maintenance (least squares over the inspections)")
    fig.colorbar(im, ax=ax, label="rate_um_per_shot", pad=0.01)
    return _png(fig)


def build_report(store, launcher_id: str, progress: Callable[[str], None] | None = None) -> str:
    """The report's HTML for ``launcher_id``; ``progress(stage)`` is told each stage as it begins."""
    say = progress or (lambda _stage: None)
    def q(sql: str, *extra) -> list[dict]:  # every query of the report is about this launcher (bound: ?)
        return store.query(sql, [launcher_id, *extra]).to_pylist()

    runs = q("SELECT run_id, shot_count, started_at, n_frames, n_frames_skipped, step_mm, rms_median_um, notes "
             "FROM runs WHERE launcher_id = ? ORDER BY shot_count, started_at, run_id")
    if not runs:
        raise StoreError(f"launcher {launcher_id!r} has no runs in the store", file=str(store.root))
    alerts = alert_records(store, launcher_id)
    open_alerts = [a for a in alerts if a["status"] == "open"]
    cleared = [a for a in alerts if a["status"] != "open"]
    latest = runs[-1]
    findings = q("SELECT * FROM findings WHERE launcher_id = ? AND run_id = ? ORDER BY abs(depth_um) DESC",
                 latest["run_id"])
    trends = q("SELECT * FROM wear_trends WHERE launcher_id = ? ORDER BY region, metric")
    tmap = {(t["region"], t["metric"]): t for t in trends}
    limits_source = alerts[0]["limits_source"] if alerts else None
    try:
        limits = load_limits(store.root)
    except Exception:  # the report still renders without limits
        limits = None
    limits_source = limits_source or (limits.source if limits else "none")

    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Bore report {html.escape(launcher_id)}</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1>Bore health report: launcher {html.escape(launcher_id)}</h1>",
             f"<p class='sub'>latest inspection {html.escape(latest['run_id'])} at {latest['shot_count']:,} shots "
             f"({latest['started_at']:%Y-%m-%d}); {len(runs)} inspection(s); generated "
             f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC</p>"]
    for st in store.query("SELECT stale_reason FROM fleet_status WHERE launcher_id = ? AND stale",
                          [launcher_id]).to_pylist():  # never shown as current when stale (pipelines/freshness.py)
        parts.append(f"<div class='banner'>The trends, findings and alerts below are <b>STALE</b>: "
                     f"{html.escape(str(st['stale_reason']))}. Run 'bore refresh --launcher "
                     f"{html.escape(launcher_id)}'.</div>")
    if "example" in str(limits_source):
        parts.append(f"<div class='banner'>Alerts are judged against the <b>EXAMPLE limits</b> "
                     f"({html.escape(str(limits_source))}). Replace them with the launcher's maintenance limits "
                     "(STORE/limits.toml) before acting on them.</div>")
    # 1. open alerts
    parts.append(f"<h2>Open alerts ({len(open_alerts)})</h2>")
    if open_alerts:
        parts.append(_table(open_alerts, [("level", "level", None), ("message", "what", None),
                                          ("value", "value", 3), ("threshold", "threshold", 3)]))
    else:
        parts.append("<p class='ok'>No open alerts: the latest inspection is within all limits.</p>")
    # 2. findings
    prev = findings[0]["previous_run_id"] if findings else (runs[-2]["run_id"] if len(runs) > 1 else None)
    parts.append(f"<h2>Changes since the previous inspection ({len(findings)})</h2>")
    if prev is None:
        parts.append("<p class='note'>Only one inspection: nothing to compare with.</p>")
    else:
        parts.append(f"<p class='note'>{html.escape(latest['run_id'])} against {html.escape(prev)}: connected areas whose "
                     "deviation changed by more than the threshold beyond the rail's general wear (green boxes on the map).</p>")
        parts.append(_table(findings, [("kind", "kind", None), ("region", "region", None),
                                       ("z_min_mm", "z from mm", 0), ("z_max_mm", "z to mm", 0),
                                       ("s_min_mm", "s from mm", 0), ("s_max_mm", "s to mm", 0),
                                       ("depth_um", "depth_um", 0), ("area_mm2", "area_mm2", 0),
                                       ("volume_mm3", "volume_mm3", 2)]))
    # 2b. events: local features far beyond their region's level, apart from the wear
    events = q("SELECT * FROM events WHERE launcher_id = ? ORDER BY persists DESC, abs(depth_um) DESC")
    parts.append(f"<h2>Events ({len(events)})</h2>")
    if events:
        parts.append("<p class='note'>Foreign bodies, deposit lumps and pits far beyond their region's general level: "
                     "reported on their own and left out of the wear trends, forecasts and the wear-rate map.</p>")
        parts.append(_table(events, [("kind", "kind", None), ("region", "region", None), ("z_mm", "z mm", 0),
                                     ("s_mm", "s mm", 1), ("depth_um", "depth_um", 0), ("area_mm2", "area_mm2", 0),
                                     ("first_run_id", "first seen", None), ("last_run_id", "last seen", None),
                                     ("persists", "persists", None)]))
    else:
        parts.append("<p class='ok'>No events.</p>")
    # 3. runs
    parts.append("<h2>Inspections</h2>")
    parts.append(_table(runs, [("run_id", "run", None), ("shot_count", "shot_count", 0), ("started_at", "started (UTC)", None),
                               ("n_frames", "frames", 0), ("n_frames_skipped", "skipped", 0), ("step_mm", "step_mm", 1),
                               ("rms_median_um", "median rms_um", 2), ("notes", "notes", None)]))
    # 4. latest deviation map
    say("deviation map of the latest inspection")
    step = grid_step_mm(runs)
    cells = run_cells(store, latest["run_id"], step)  # every trusted cell, events included
    bins = cells.bins
    grid = resample_z(cells.z_mm, cells.deviation_um, step, bins.bin_mm, bins.centres_mm)
    parts.append("<h2>Latest deviation map</h2>")
    parts.append(_deviation_map(grid, bins, findings, f"{latest['run_id']} at {latest['shot_count']:,} shots: "
                                "bore surface unrolled over (z, s)"))
    # 5. straightness
    say(f"straightness of {len(runs)} inspection(s)")
    curves = []
    for r in runs:
        t = store.read_run_table(r["run_id"], "straightness", ["z_mm", "side_um", "arch_um"]).to_pydict()
        curves.append((f"{r['shot_count']} ({r['run_id'][-1]})", t["z_mm"], t["side_um"], t["arch_um"]))
    parts.append("<h2>Straightness (eq. 8)</h2>")
    parts.append(_straightness_plot(curves))
    # 6. trends
    say("trend plots")
    parts.append("<h2>Wear trends and forecasts</h2>")
    summ = q("SELECT r.shot_count, r.region, r.mean_um, r.p99_um, r.min_um FROM region_summary r "
             "WHERE r.launcher_id = ? ORDER BY shot_count")
    st_max = q("SELECT shot_count, max(abs(side_um)) AS max_abs_side_um, max(abs(arch_um)) AS max_abs_arch_um "
               "FROM straightness WHERE launcher_id = ? GROUP BY run_id, shot_count ORDER BY shot_count")
    plots = []
    regions = sorted({s["region"] for s in summ})
    for region in regions:
        metric = "p99_um" if "rail" in region else "min_um"
        rows = [s for s in summ if s["region"] == region and s[metric] is not None]
        series = (np.array([s["shot_count"] for s in rows], float), np.array([s[metric] for s in rows], float))
        lv = limits.levels_for(region, metric) if limits else None
        plots.append(_trend_plot(series, tmap.get((region, metric)), lv, f"{region} {metric}"))
    for metric in ("max_abs_side_um", "max_abs_arch_um"):
        series = (np.array([s["shot_count"] for s in st_max], float),
                  np.array([np.nan if s[metric] is None else s[metric] for s in st_max], float))
        lv = limits.levels_for("bore", metric) if limits else None
        plots.append(_trend_plot(series, tmap.get(("bore", metric)), lv, f"straightness {metric}"))
    parts.append("<div style='display:grid;grid-template-columns:1fr 1fr;gap:8px'>" + "".join(plots) + "</div>")
    shown = [t for t in trends if t["metric"] in ("p99_um", "mean_um", "min_um", "max_abs_side_um", "max_abs_arch_um")]
    parts.append(_table(shown, [("region", "region", None), ("metric", "metric", None),
                                ("rate_um_per_shot", "rate um/shot", 4), ("rate_low_um_per_shot", "low", 4),
                                ("rate_high_um_per_shot", "high", 4), ("n_runs", "runs", 0),
                                ("latest_value_um", "latest um", 1), ("threshold_um", "limit um", 0),
                                ("forecast_shot_count", "limit at shots", 0), ("forecast_low_shot_count", "from", 0),
                                ("forecast_high_shot_count", "to", 0), ("status", "status", None)]))
    parts.append("<p class='note'>Rate: Theil-Sen slope with its 90 % interval. Forecast: where the line reaches the "
                 "limit, with the 90 % prediction interval; given only when the slope is significant (least-squares "
                 "t-test, p &lt; 0.05, at least 3 inspections since the last maintenance).</p>")
    # 7. wear-rate map
    say("wear-rate map")
    rm = q("SELECT z_mm, s_mm, rate_um_per_shot FROM wear_rate_map WHERE launcher_id = ?")
    img = _rate_map_plot(rm, bins)
    parts.append("<h2>Where it wears</h2>")
    parts.append(img or "<p class='note'>Fewer than 3 inspections since the last maintenance: no wear-rate map yet.</p>")
    worst = q("SELECT region, z_mm, s_mm, rate_um_per_shot, latest_um FROM wear_rate_map WHERE launcher_id = ? "
              "AND rate_um_per_shot IS NOT NULL ORDER BY rate_um_per_shot DESC LIMIT 5")
    if worst:
        parts.append("<p>Fastest-wearing cells:</p>" + _table(worst, [("region", "region", None), ("z_mm", "z_mm", 0),
                                                                    ("s_mm", "s_mm", 1), ("rate_um_per_shot", "rate um/shot", 4),
                                                                    ("latest_um", "latest deviation_um", 0)]))
    # 8. cleared alerts
    parts.append(f"<h2>Cleared alerts ({len(cleared)})</h2>")
    parts.append(_table(cleared, [("max_level", "highest level", None), ("message", "what", None)]))
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(store, launcher_id: str, out: Path, progress: Callable[[str], None] | None = None) -> Path:
    """Write the report atomically; returns its path. ``progress``: as :func:`build_report`."""
    text = build_report(store, launcher_id, progress)
    out = Path(out)
    atomic_write_bytes(out, text.encode())
    os.chmod(out, 0o644)  # a report is for reading by others
    return out
