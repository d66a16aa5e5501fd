"""The maintenance planner's report: one self-contained HTML file per launcher (plots embedded as
base64 PNG, no external resources).

Order: **time to act** (the ``maintenance_plan``: forecast to every level, most urgent first, the next
inspection), open alerts with where they are (linked to zoomed crops) and their acknowledgement,
the latest deviation map with the alerts, findings and events marked, the crops, the cross-section
of the worst frame against the design profile, the changes since the previous inspection
(difference map and findings), the events (foreign bodies, lumps, pits: apart from the wear), the
trends of every metric with limits or an open alert, straightness, where it wears (wear-rate map,
hot spots), every inspection run with what happened to it, cleared alerts. A banner at the top says
when the launcher's fleet datasets are stale (pipelines/freshness.py).

Modules: ``html`` (style, tables, PNG), ``sections`` (the tables), ``maps`` (maps, crops,
cross-section), ``trends`` (trend and straightness plots).
"""
from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

import numpy as np

from analytics.errors import StoreError
from analytics.hotspots import hot_spots
from analytics.profile import BoreProfile
from analytics.zgrid import resample_z
from storage.files import atomic_write_bytes

from ..fleet import alert_records, grid_step_mm, load_limits
from ..fleet_quality import run_cells
from ..plan import launcher_plan
from . import maps, sections, size, trends
from .html import CSS, esc, level_text, table

__all__ = ["build_report", "write_report"]

MAX_CROPS = 12
PLOTTED = {"rail": ("p99_um",), "insulator": ("min_um",)}  # plotted even without limits


def _grid(store, run_id: str, step: float):
    """A stored run's deviation on the common z grid, every trusted cell (events included: the maps
    show them), and its contour bins (``fleet_quality.run_cells``)."""
    cells = run_cells(store, run_id, step)
    bins = cells.bins
    return resample_z(cells.z_mm, cells.deviation_um, step, bins.bin_mm, bins.centres_mm), bins


def _box(r: dict) -> tuple:
    return r["z_min_mm"], r["z_max_mm"], r["s_min_mm"], r["s_max_mm"]


LABELS = {"alert": "A", "finding": "F", "event": "E"}


def _crops(store, latest, grid, bins, step, open_alerts, findings, events):
    """HTML of the crops and the anchors: ('alert', i) / ('finding', i) / ('event', i) -> element id.
    An event's alert shares the event's crop."""
    anchors, html_parts, grids = {}, [], {latest["run_id"]: grid}
    by_metric = {f"event {e['event_id']}": e for e in events}
    items = [("alert", i, a, _box(by_metric[a["metric"]]) if a["metric"] in by_metric else None)
             for i, a in enumerate(open_alerts, 1)] + \
            [("finding", i, f, _box(f)) for i, f in enumerate(findings, 1)] + \
            [("event", i, dict(e, run_id=e["last_run_id"]), _box(e)) for i, e in enumerate(events, 1)]
    spots: dict = {}  # one crop per place: alerts of one spot (a rail's mean and p99) share it
    for kind, i, r, box in items:
        if r.get("z_mm") is None or r.get("s_mm") is None:
            if kind == "alert" and r["region"] == "bore":
                anchors[(kind, i)] = "straightness"
            continue
        key = (r.get("run_id") or latest["run_id"], round(r["z_mm"], 3), round(r["s_mm"], 3), box)
        spots.setdefault(key, []).append((kind, i, r))
    for (rid, z, s, box), group in list(spots.items())[:MAX_CROPS]:
        if rid not in grids:
            grids[rid] = _grid(store, rid, step)[0]
        labels = [f"{LABELS[kind]}{i}" for kind, i, _ in group]
        anchor = f"crop-{labels[0]}"
        whats = []
        for (kind, i, r), label in zip(group, labels):
            anchors[(kind, i)] = anchor
            whats.append(f"<b>{label}</b> " + esc(r["message"] if kind == "alert" else
                                                  f"{r['kind']} {r['depth_um']:+,.0f} um in {r['region']}"))
        img = maps.crop(grids[rid], bins, z, s, f"{', '.join(labels)}: {rid}, z {z:,.0f} mm, s {s:.1f} mm", box=box)
        html_parts.append(f"<div class='crop' id='{anchor}'>{'<br>'.join(whats)}<br>{img}</div>")
    return anchors, ("<div class='crops'>" + "".join(html_parts) + "</div>") if html_parts else ""


def _worst_frame(store, run_id: str, bins, profile):
    rows = store.query("SELECT frame, z_mm, deviation_um FROM deviation WHERE run_id = ? AND deviation_um IS NOT NULL "
                       "ORDER BY abs(deviation_um) DESC, frame, bin LIMIT 1", [run_id]).to_pylist()
    if not rows:
        return ""
    w = rows[0]
    t = store.query("SELECT s_mm, deviation_um FROM deviation WHERE run_id = ? AND frame = ? ORDER BY s_mm",
                    [run_id, w["frame"]]).to_pydict()
    title = (f"{run_id}, frame {w['frame']} at z {w['z_mm']:,.0f} mm: the frame with the largest |deviation| "
             f"({w['deviation_um']:+,.0f} um) against the design profile")
    return maps.cross_section(profile, bins, t["s_mm"], t["deviation_um"], title)


def _trend_plots(q, tmap, plan_rows, open_alerts, limits, current):
    """Plots of every metric in the plan (most urgent first), of every metric with an open alert, and
    of the rails' p99 and the insulators' min."""
    summ = q("SELECT shot_count, region, mean_um, p01_um, p99_um, min_um, max_um FROM region_summary "
             "WHERE launcher_id = ? ORDER BY shot_count")
    st_max = q("SELECT shot_count, max(abs(side_um)) AS max_abs_side_um, max(abs(arch_um)) AS max_abs_arch_um "
               "FROM straightness WHERE launcher_id = ? GROUP BY run_id, shot_count ORDER BY shot_count")
    want = [(p["region"], p["metric"]) for p in plan_rows]
    want += [(a["region"], a["metric"].partition("_rate_vs_")[0]) for a in open_alerts]
    regions = sorted({s["region"] for s in summ})
    want += [(r, m) for r in regions for key, ms in PLOTTED.items() if key in r for m in ms]
    plans = {(p["region"], p["metric"]): p for p in plan_rows}
    alerted = {(a["region"], a["metric"].partition("_rate_vs_")[0]) for a in open_alerts}
    out = []
    for region, metric in dict.fromkeys(want):
        rows = st_max if region == "bore" else [s for s in summ if s["region"] == region]
        if not rows or metric not in rows[0]:
            continue
        x = np.array([s["shot_count"] for s in rows], float)
        y = np.array([np.nan if s[metric] is None else s[metric] for s in rows], float)
        p = plans.get((region, metric))
        lv = limits.levels_for(region, metric) if limits else None
        flag = " - OPEN ALERT" if (region, metric) in alerted else ""
        title = (f"{'straightness' if region == 'bore' else region} {metric}: "
                 f"{level_text(p['level']) if p else 'no limits'}{flag}")
        out.append(trends.trend_plot(x, y, tmap.get((region, metric)), p, lv, title, current))
    return out


def build_report(store, launcher_id: str, progress: Callable[[str], None] | None = None, catalog=None) -> str:
    """The report's HTML for ``launcher_id``; ``progress(stage)`` is told each stage as it begins;
    ``catalog`` (optional) gives the acknowledgements and every run's outcome."""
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
    current = float(latest["shot_count"])
    findings = q("SELECT * FROM findings WHERE launcher_id = ? AND run_id = ? ORDER BY abs(depth_um) DESC",
                 latest["run_id"])
    events = q("SELECT * FROM events WHERE launcher_id = ? ORDER BY persists DESC, abs(depth_um) DESC")
    trend_rows = q("SELECT * FROM wear_trends WHERE launcher_id = ? ORDER BY region, metric")
    tmap = {(t["region"], t["metric"]): t for t in trend_rows}
    plan_rows = launcher_plan(store, launcher_id)
    try:
        limits = load_limits(store.root)
    except Exception:  # the report still renders without limits
        limits = None
    limits_source = (alerts[0]["limits_source"] if alerts else None) or (limits.source if limits else "none")
    acks = sections.ack_index(catalog.alerts(launcher_id=launcher_id)) if catalog is not None else {}
    not_ingested = [r for r in catalog.runs(launcher_id=launcher_id) if r["status"] == "failed"] if catalog else []

    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Bore report {esc(launcher_id)}</title>"
             f"<style>{CSS}</style></head><body>",
             f"<h1>Bore health report: launcher {esc(launcher_id)}</h1>",
             f"<p class='sub'>latest inspection {esc(latest['run_id'])} at {latest['shot_count']:,} shots "
             f"({latest['started_at']:%Y-%m-%d}); {len(runs)} inspection(s) stored; generated "
             f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC</p>"]
    for st in q("SELECT stale_reason FROM fleet_status WHERE launcher_id = ? AND stale"):
        # never shown as current when stale (pipelines/freshness.py)
        parts.append(f"<div class='banner'>The plan, trends, findings and alerts below are <b>STALE</b>: "
                     f"{esc(st['stale_reason'])}. Run 'bore refresh --launcher {esc(launcher_id)}'.</div>")
    if "example" in str(limits_source):
        parts.append(f"<div class='banner'>Alerts and forecasts are judged against the <b>EXAMPLE limits</b> "
                     f"({esc(limits_source)}). Replace them with the launcher's maintenance limits "
                     "(STORE/limits.toml) before acting on them.</div>")
    if not_ingested:
        parts.append(f"<div class='banner'><b>{len(not_ingested)} inspection run(s) of {esc(launcher_id)} were not "
                     "ingested</b> (refused or failed): they are in no map or trend. See "
                     "<a href='#runs'>Every inspection run</a> for the reasons.</div>")
    say("maintenance plan and alerts")
    parts.append("<h2 id='plan'>Time to act</h2>")
    parts.append(sections.plan_section(plan_rows, launcher_id))
    # where: the latest map, its crops, the worst frame
    say("deviation map, crops and cross-section of the latest inspection")
    step = grid_step_mm(runs)
    grid, bins = _grid(store, latest["run_id"], step)
    anchors, crops_html = _crops(store, latest, grid, bins, step, open_alerts, findings, events)
    parts.append(f"<h2>Open alerts ({len(open_alerts)})</h2>")
    parts.append(sections.alerts_section(open_alerts, acks, anchors))
    marks: dict = {}  # alerts at one spot share a mark: "A3, A4"
    for i, a in enumerate(open_alerts, 1):
        if a.get("z_mm") is not None and a.get("s_mm") is not None and a["run_id"] == latest["run_id"]:
            marks.setdefault((a["z_mm"], a["s_mm"]), []).append(f"A{i}")
    for i, e in enumerate(events, 1):
        if e["last_run_id"] == latest["run_id"]:
            marks.setdefault((e["z_mm"], e["s_mm"]), []).append(f"E{i}")
    marks = [(", ".join(v), z, s) for (z, s), v in marks.items()]
    parts.append("<h2>Latest deviation map</h2>")
    parts.append(maps.deviation_map(grid, bins, findings, marks, f"{latest['run_id']} at {latest['shot_count']:,} "
                                    "shots: bore surface unrolled over (z, s); A: open alerts, F: findings, E: events"))
    if crops_html:
        parts.append("<h3>Where each alert, finding and event is (zoomed, own colour scale)</h3>" + crops_html)
    profile = BoreProfile.from_dict(json.loads(store.read_run_bytes(latest["run_id"], "profile.json")))
    parts.append("<h3>Cross-section of the worst frame</h3>" + _worst_frame(store, latest["run_id"], bins, profile))
    # changes since the previous inspection
    prev = runs[-2] if len(runs) > 1 else None
    parts.append(f"<h2>Changes since the previous inspection ({len(findings)})</h2>")
    if prev is None:
        parts.append("<p class='note'>Only one inspection: nothing to compare with.</p>")
    else:
        say("difference against the previous inspection")
        prev_grid = _grid(store, prev["run_id"], step)[0]
        parts.append(maps.difference_map(grid, prev_grid, bins, findings,
                                         f"{latest['run_id']} minus {prev['run_id']} ({prev['shot_count']:,} -> "
                                         f"{latest['shot_count']:,} shots)") or "")
        parts.append(f"<p class='note'>Findings: connected areas whose deviation changed by more than the threshold "
                     f"beyond the rail's general wear, {esc(latest['run_id'])} against {esc(prev['run_id'])}.</p>")
        parts.append(sections.findings_table(findings, anchors))
    parts.append(sections.events_section(events, anchors))
    # trends
    say("trend plots")
    parts.append("<h2>Wear trends and forecasts</h2>")
    plots = _trend_plots(q, tmap, plan_rows, open_alerts, limits, current)
    parts.append("<div class='grid2'>" + "".join(plots) + "</div>")
    order = {(p["region"], p["metric"]): p["urgency"] for p in plan_rows}
    shown = sorted((t for t in trend_rows if (t["region"], t["metric"]) in order or t["metric"] in
                    ("p99_um", "mean_um", "min_um")), key=lambda t: (order.get((t["region"], t["metric"]), 99),
                                                                     t["region"], t["metric"]))
    parts.append(table(shown, [("region", "region", None), ("metric", "metric", None),
                               ("rate_um_per_shot", "rate um/shot", 4), ("rate_low_um_per_shot", "low", 4),
                               ("rate_high_um_per_shot", "high", 4), ("n_runs", "runs", 0),
                               ("latest_value_um", "latest um", 1), ("value_u95_um", "± um (95 %)", 1),
                               ("threshold_um", "limit um", 0),
                               ("forecast_shot_count", "limit at shots", 0), ("forecast_low_shot_count", "from", 0),
                               ("forecast_high_shot_count", "to", 0), ("status", "status", None)]))
    parts.append("<p class='note'>Rate: Theil-Sen slope with its 90 % interval, widened by what the runs' "
                 "systematic uncertainty can move it (when stated). Forecast: where the line reaches the "
                 "level, with the 90 % prediction interval (widened likewise); only when the slope is significant (least-squares "
                 "t-test, p &lt; 0.05, at least 3 inspections since the last maintenance). Plots: the axes cover the "
                 "inspections and the levels reached plus the next one; the dotted line is the latest inspection.</p>")
    # straightness
    say(f"straightness of {len(runs)} inspection(s)")
    curves = []
    for r in runs:
        t = store.read_run_table(r["run_id"], "straightness", ["z_mm", "side_um", "arch_um"]).to_pydict()
        curves.append((f"{r['shot_count']:,} ({r['run_id']})", t["z_mm"], t["side_um"], t["arch_um"]))
    st_levels = {m: limits.levels_for("bore", m) for m in ("max_abs_side_um", "max_abs_arch_um")} if limits else {}
    st_plan = {p["metric"]: p for p in plan_rows if p["region"] == "bore"}
    parts.append("<h2 id='straightness'>Straightness (eq. 8)</h2>")
    parts.append(trends.straightness_plot(curves, st_levels, st_plan))
    # the bore's size (analytics/boresize.py)
    say("bore height and width")
    parts.append("<h2 id='size'>Bore height and width</h2>")
    parts.append(size.size_section(q, tmap, plan_rows, limits, current, latest["run_id"]))
    # where it wears
    say("wear-rate map and hot spots")
    rm = q("SELECT z_mm, s_mm, rate_um_per_shot FROM wear_rate_map WHERE launcher_id = ?")
    spots = _hot_spots(rm, bins)
    img = maps.rate_map_plot(rm, bins, spots)
    parts.append("<h2>Where it wears</h2>")
    parts.append(img or "<p class='note'>Fewer than 3 inspections since the last maintenance: no wear-rate map yet.</p>")
    if spots:
        parts.append("<p>Hot spots: the fastest-wearing cells, grouped into connected areas (H1... on the map; "
                     "a cell is hot when its rate beyond the general rate at its contour position is unusual for its region: median + 4 MAD and its top 1 %, analytics/hotspots.py):</p>"
                     + sections.hot_spots_table(spots, bins.regions))
    parts.append("<h2 id='runs'>Every inspection run</h2>")
    parts.append(sections.runs_section(catalog, launcher_id))
    parts.append("<h3>Stored inspections</h3>")
    parts.append(table(runs, [("run_id", "run", None), ("shot_count", "shot_count", 0),
                              ("started_at", "started (UTC)", None), ("n_frames", "frames", 0),
                              ("n_frames_skipped", "skipped", 0), ("step_mm", "step_mm", 1),
                              ("rms_median_um", "median rms_um", 2), ("notes", "notes", None)]))
    parts.append(f"<h2>Cleared alerts ({len(cleared)})</h2>")
    parts.append(table(cleared, [("max_level", "highest level", None), ("message", "what", None)]))
    parts.append("</body></html>")
    return "\n".join(parts)


def _hot_spots(rows: list[dict], bins):
    r = [x for x in rows if x["rate_um_per_shot"] is not None and np.isfinite(x["rate_um_per_shot"])]
    if not r:
        return []
    z = np.array([x["z_mm"] for x in r])
    s = np.array([x["s_mm"] for x in r])
    zu, zi = np.unique(z, return_inverse=True)
    su, si = np.unique(s, return_inverse=True)
    img = np.full((zu.size, su.size), np.nan)
    img[zi, si] = [x["rate_um_per_shot"] for x in r]
    region = bins.region[bins.index_of_s(su)]
    return hot_spots(img, zu, su, region, max_spots=8)


def write_report(store, launcher_id: str, out: Path, progress: Callable[[str], None] | None = None,
                 catalog=None) -> Path:
    """Write the report atomically; returns its path. ``progress``, ``catalog``: as :func:`build_report`."""
    text = build_report(store, launcher_id, progress, catalog)
    out = Path(out)
    atomic_write_bytes(out, text.encode())
    os.chmod(out, 0o644)  # a report is for reading by others
    return out
