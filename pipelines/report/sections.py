"""The report's tables: the maintenance plan (first), the open alerts with where they are and their
acknowledgement, the findings, every inspection run with what happened to it, and the hot spots."""
from __future__ import annotations

import math

from analytics.uncertainty import within_u95
from pipelines.inspections import inspection_rows
from pipelines.plan import HORIZON_X, forecast_text, next_inspection_of, reached

from .html import badge, esc, fmt, no_forecast_reason, table

__all__ = ["plan_section", "alerts_section", "findings_table", "events_section", "runs_section", "hot_spots_table",
           "where_link", "ack_index"]


def plan_section(rows: list[dict], launcher_id: str) -> str:
    """"Time to act": the plan rows, most urgent first, and the suggested next inspection."""
    if not rows:
        return ("<p class='note'>No maintenance plan: no limits apply to this launcher's metrics, or the store "
                "predates the plan ('bore refresh' computes it).</p>")
    cur = rows[0]["shot_count"]
    horizon = HORIZON_X * max(cur, 1)
    out = []
    nxt = next_inspection_of(rows)
    if nxt:
        out.append(f"<div class='next'>Next inspection of {esc(launcher_id)}: <b>by {nxt[0]:,.0f} shots</b> "
                   f"({nxt[0] - cur:,.0f} after the latest, at {cur:,} shots): {esc(nxt[1])}.</div>")
    body = []
    for r in rows:
        u95 = r.get("value_u95_um")
        value = fmt(r["value_um"], 1) + (f" &plusmn; {fmt(u95, 1)}" if u95 is not None and math.isfinite(u95) else "")
        cells = [f"<td class='num'>{r['urgency']}</td>", f"<td>{esc(r['region'])}</td>", f"<td>{esc(r['metric'])}</td>",
                 f"<td class='num'>{value}</td>", f"<td>{badge(r['level'])}{level_note(r)}</td>"]
        for lv in ("watch", "warning", "limit"):
            text = forecast_text(r[f"{lv}_shot_count"], r[f"{lv}_low_shot_count"], r[f"{lv}_high_shot_count"],
                                 reached(r, lv), horizon, thousands=True)
            strong = lv == r["next_level"] and text not in ("-",) and not text.startswith(">")
            cells.append(f"<td class='fc'>{'<b>' if strong else ''}{esc(text)}{'</b>' if strong else ''}"
                         f"<br><span class='note'>{fmt(r[f'{lv}_um'], 0)} um</span></td>")
        cells.append(f"<td class='num'>{fmt(r['next_inspection_shot_count'], 0)}</td>")
        why = r["next_inspection_rule"]
        between = limit_between(r)
        if between:
            why = f"{between}; {why}"
        if r["next_level"] and not math.isfinite(r["next_level_shot_count"] or math.nan):
            why += f"; no forecast to {r['next_level']}: {no_forecast_reason(r['forecast_status'])}"
        cells.append(f"<td class='note'>{esc(why)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    head = ("<tr><th>#</th><th>region</th><th>metric</th><th>latest value_um</th><th>level now</th>"
            "<th>to watch (shots)</th><th>to warning (shots)</th><th>to limit (shots)</th>"
            "<th>inspect by (shots)</th><th>why</th></tr>")
    out.append(f"<table>{head}{''.join(body)}</table>")
    out.append("<p class='note'>Most urgent first: a higher level now, then the earliest plausible shot count of "
               "the next level. Each forecast is the shot count where the wear trend (Theil-Sen fit since the last "
               "maintenance, the <code>wear_trends</code> view) reaches the level, with its 90 % prediction interval "
               f"in brackets; <i>&gt; N</i>: beyond {HORIZON_X}x the latest shot count; <i>-</i>: no forecast (too "
               "few inspections, a slope not significant, or not approaching). <b>Inspect by</b>: the usual interval "
               "between inspections, or sooner, at the lower end of the next level's 90 % interval, but not sooner "
               "than a quarter interval (analytics/plan.py). The same rows: view <code>maintenance_plan</code>, "
               "<code>bore plan</code>. <b>&plusmn;</b>: the latest value's 95 % uncertainty when the registration "
               "states it (of a percentile or an extreme, its cells' median); a level within it "
               "is marked, and the intervals include the part of it that does not average down "
               "(docs/accuracy.md, section Uncertainty).</p>")
    return "\n".join(out)


def level_note(r: dict) -> str:
    """A plan row's level when its value is within its 95 % uncertainty of a level's threshold: the
    level may not be reached yet, or the next one may already be (empty otherwise)."""
    u = r.get("value_u95_um")
    if u is None or not math.isfinite(u) or r.get("value_um") is None:
        return ""
    notes = []
    for lv, say in ((r.get("level"), "may still be below {lv}"), (r.get("next_level"), "may already be at {lv}")):
        thr = r.get(f"{lv}_um") if lv and lv != "none" else None
        if thr is not None and math.isfinite(thr) and within_u95(r["value_um"], thr, u):
            notes.append(say.format(lv=lv))
    return "".join(f"<br><span class='note'>{esc(n)} (within &plusmn;{u:.0f} um)</span>" for n in notes)


def limit_between(r: dict) -> str:
    """``limit reached between X and Y shots`` (``after X`` when the interval is open) from a plan row's
    limit forecast; empty without one."""
    lo, hi = r.get("limit_low_shot_count"), r.get("limit_high_shot_count")
    if r.get("limit_shot_count") is None or not math.isfinite(r["limit_shot_count"]) or lo is None \
            or not math.isfinite(lo):
        return ""
    if hi is None or not math.isfinite(hi):
        return f"limit reached after {max(lo, 0):,.0f} shots (no upper bound)"
    return f"limit reached between {max(lo, 0):,.0f} and {hi:,.0f} shots"


def ack_index(catalog_alerts: list[dict]) -> dict:
    """Catalog alerts by the store alert's key (launcher, region, metric, kind, raising run)."""
    return {(a["launcher_id"], a["region"], a["metric"], a["kind"], a["raised_run_id"]): a for a in catalog_alerts}


def where_link(r: dict, anchor: str | None) -> str:
    """``z 570 mm, s 25.5 mm, frame 70`` linking to the crop ``anchor``."""
    if r.get("z_mm") is None:
        return "-"
    text = f"z {r['z_mm']:,.0f} mm" + (f", s {r['s_mm']:.1f} mm" if r.get("s_mm") is not None else "") + \
        (f", frame {r['frame']}" if r.get("frame") is not None else "")
    return f"<a href='#{anchor}'>{esc(text)}</a>" if anchor else esc(text)


def alerts_section(open_alerts: list[dict], acks: dict, anchors: dict) -> str:
    """The open alerts: level, message, where (linked to its crop), acknowledgement."""
    if not open_alerts:
        return "<p class='ok'>No open alerts: the latest inspection is within all limits.</p>"
    rows = []
    for i, a in enumerate(open_alerts, 1):
        c = acks.get((a["launcher_id"], a["region"], a["metric"], a["kind"], a["raised_run_id"]))
        ack = "<span class='bad'>not acknowledged</span>"
        if c and c["acknowledged_at"]:
            ack = (f"{esc(c['acknowledged_by'])}, {c['acknowledged_at']:%Y-%m-%d}: "
                   f"{esc(c.get('acknowledged_note') or '')}")
        ident = f"A{i}" + (f" (id {c['alert_id']})" if c else "")
        rows.append({"id": ident, "level": a["level"], "message": a["message"],
                     "where": where_link(a, anchors.get(("alert", i))), "ack": ack})
    return table(rows, [("id", "alert", None), ("level", "level", None), ("message", "what", None),
                        ("where", "where (latest run)", None), ("ack", "acknowledged", None)], raw=("where", "ack")) + \
        ("<p class='note'>A1... mark the spots on the deviation map; the link opens a zoomed crop. "
         "<code>bore alerts ack ID --note TEXT</code> records an acknowledgement in the run catalog.</p>")


def _significance(f: dict) -> str:
    """A finding's change against its 95 % uncertainty: ``+- u``, and "not significant" when the change
    is within it ("-" when no uncertainty is stated)."""
    u = f.get("depth_u95_um")
    if u is None or not math.isfinite(u):
        return "-"
    return f"± {u:.0f}" + ("" if f.get("significant") else ": not significant")


def findings_table(findings: list[dict], anchors: dict) -> str:
    rows = [dict(f, id=f"F{i}", where=where_link(f, anchors.get(("finding", i))), u95=_significance(f))
            for i, f in enumerate(findings, 1)]
    return table(rows, [("id", "finding", None), ("kind", "kind", None), ("region", "region", None),
                        ("where", "peak", None), ("z_min_mm", "z from mm", 0), ("z_max_mm", "z to mm", 0),
                        ("s_min_mm", "s from mm", 1), ("s_max_mm", "s to mm", 1), ("depth_um", "change_um", 0),
                        ("u95", "95 % uncertainty um", None),
                        ("area_mm2", "area_mm2", 0), ("volume_mm3", "volume_mm3", 2)], raw=("where",))


def events_section(events: list[dict], anchors: dict) -> str:
    """The events (analytics/events.py): local features far beyond their region's level, with where
    they are (linked to their crop), apart from the wear."""
    head = f"<h2>Events ({len(events)})</h2>"
    if not events:
        return head + "<p class='ok'>No events.</p>"
    rows = [dict(e, id=f"E{i}", where=where_link(e, anchors.get(("event", i)))) for i, e in enumerate(events, 1)]
    return head + ("<p class='note'>Foreign bodies, deposit lumps and pits far beyond their region's general level: "
                   "reported on their own and left out of the wear trends, forecasts and the wear-rate map.</p>") + \
        table(rows, [("id", "event", None), ("kind", "kind", None), ("region", "region", None),
                     ("where", "where", None), ("depth_um", "depth_um", 0), ("area_mm2", "area_mm2", 0),
                     ("first_run_id", "first seen", None), ("last_run_id", "last seen", None),
                     ("persists", "persists", None)], raw=("where",))


def runs_section(catalog, launcher_id: str) -> str:
    """Every run the catalog has for the launcher: ingested, refused (which check, or bad input) or
    failed, with the reason and the folder it came from."""
    if catalog is None:
        return "<p class='note'>No run catalog opened: only the stored inspections are listed above.</p>"
    rows = inspection_rows(catalog, launcher_id)
    bad = [r for r in rows if r["status"] != "ingested"]
    head = (f"<p class='note'>{len(rows)} run(s) seen, {len(rows) - len(bad)} ingested, {len(bad)} not: "
            "refused runs are not in the store and not in any trend. To retry one, fix it and deliver it again "
            "(write its DONE anew) or run <code>bore ingest FOLDER</code>.</p>")
    for r in rows:
        r["outcome_html"] = (f"<span class='bad'>{esc(r['outcome'])}</span>" if r["status"] == "failed"
                             else esc(r["outcome"]))
    return head + table(rows, [("run_id", "run", None), ("shot_count", "shot_count", 0),
                               ("outcome_html", "outcome", None), ("checks", "checks not passed", None),
                               ("reason", "reason", None), ("source_path", "delivered from", None),
                               ("attempts", "attempts", 0), ("finished_at", "finished (UTC)", None)],
                        raw=("outcome_html",))


def hot_spots_table(spots, regions) -> str:
    rows = [{"id": f"H{i}", "region": regions[h.region_index], "z_min_mm": h.z_min_mm, "z_max_mm": h.z_max_mm,
             "s_min_mm": h.s_min_mm, "s_max_mm": h.s_max_mm, "z_peak_mm": h.z_peak_mm, "s_peak_mm": h.s_peak_mm,
             "peak": h.peak_rate_um_per_shot, "mean": h.mean_rate_um_per_shot, "n_cells": h.n_cells}
            for i, h in enumerate(spots, 1)]
    return table(rows, [("id", "spot", None), ("region", "region", None), ("z_min_mm", "z from mm", 0),
                        ("z_max_mm", "z to mm", 0), ("s_min_mm", "s from mm", 1), ("s_max_mm", "s to mm", 1),
                        ("z_peak_mm", "peak z_mm", 0), ("s_peak_mm", "peak s_mm", 1),
                        ("peak", "peak rate um/shot", 3), ("mean", "mean rate um/shot", 3), ("n_cells", "cells", 0)])
