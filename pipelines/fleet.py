"""Fleet-level results of one launcher, recomputed from the store after an ingest: wear trends and
forecasts, the maintenance plan (``pipelines/plan.py``: forecast to every level, urgency, next
inspection), the common z grid with its wear-rate map, change findings between consecutive
inspections, and alerts against the limits, alerts and findings with their place in the bore
(``pipelines/locate.py``). Load, call the pure core (analytics/), store.

Limits are read from, in order: the ``limits`` path given, ``STORE/limits.toml``, or the packaged
example ``pipelines/limits.example.toml`` (example values; the alerts name the file they used).

**Comparable epochs.** Runs of other design profiles or contour bins are never compared: trends,
maintenance, findings, rate alerts and the wear-rate map are computed per epoch (pipelines/epochs.py,
:func:`compute_launcher`); the refresh state and stale launchers are pipelines/freshness.py's.

**Maintenance.** When the mean deviation of a rail drops by more than ``reset_drop_um`` between two
consecutive inspections, the bore was maintained (re-profiled) in between: trends, forecasts and the
wear-rate map use the inspections from that one on (``since_maintenance_shot_count``); alerts and
findings use the whole history, so an alert raised before maintenance clears at the first
inspection after it that is within limits.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from analytics.errors import ConfigError, DegenerateFitError
from analytics.events import EventConfig
from analytics.findings import ChangeConfig
from analytics.limits import LEVELS, Alert, Levels, MaintenanceLimits, alert_episodes, inter_inspection_rates, message
from analytics.profile import RAIL_REGIONS
from analytics.repeatability import icc
from analytics.wear import TrendConfig, fit_trend
from analytics.zgrid import ZGrid, rate_map, resample_z
from sensors.trolley_geometry import TROLLEY
from storage.fleet import FLEET_SCHEMAS

from . import fleet_quality
from .epochs import comparable_epochs, epoch_rows
from .locate import locate_alerts, locate_findings
from .plan import plan_rows
from .settings import get_settings

EXAMPLE_LIMITS = Path(__file__).with_name("limits.example.toml")
SUMMARY_METRICS = ("mean_um", "p01_um", "p99_um", "min_um", "max_um")


@dataclass(frozen=True)
class FleetConfig:
    trend: TrendConfig = field(default_factory=TrendConfig)
    change: ChangeConfig = field(default_factory=ChangeConfig)
    events: EventConfig = field(default_factory=EventConfig)
    reset_drop_um: float = 30.0
    rate_map_min_runs: int = 3


def load_limits(store_root: Path, path: Path | None = None) -> MaintenanceLimits:
    """The limits in force: ``path``, else ``$BORE_LIMITS``, else ``STORE/limits.toml``, else the
    packaged example. Every front end (ingest, refresh, report, demo, Dagster) resolves them here."""
    path = path or get_settings().limits_path
    in_store = [] if str(store_root).startswith("s3://") else [Path(store_root) / "limits.toml"]
    for p in ([Path(path)] if path else []) + in_store + [EXAMPLE_LIMITS]:
        if p.exists() or p == Path(path or ""):
            try:
                text = p.read_text()
            except OSError as exc:
                raise ConfigError(f"cannot read the limits: {exc.strerror}", file=str(p)) from None
            return MaintenanceLimits.from_toml(text, str(p))
    raise ConfigError("no limits file found", file=str(EXAMPLE_LIMITS))


def _observations(store, launcher_id: str):
    """Per run and (region, metric): the values, in inspection order."""
    q, lid = store.query, [launcher_id]
    runs = q("SELECT run_id, shot_count, started_at, step_mm FROM runs WHERE launcher_id = ? "
             "ORDER BY shot_count, started_at, run_id", lid).to_pylist()
    rs = q(f"SELECT run_id, region, {', '.join(SUMMARY_METRICS)} FROM region_summary "
           "WHERE launcher_id = ?", lid).to_pylist()
    st = q("SELECT s.run_id, max(abs(side_um)) AS max_abs_side_um, max(abs(arch_um)) AS max_abs_arch_um "
           "FROM straightness s WHERE launcher_id = ? GROUP BY s.run_id", lid).to_pylist()
    order = {r["run_id"]: i for i, r in enumerate(runs)}
    obs: dict[tuple[str, str], np.ndarray] = {}
    n = len(runs)
    rs = [row for row in rs if row["run_id"] in order]  # a run stored meanwhile (no snapshot): next refresh
    st = [row for row in st if row["run_id"] in order]
    for row in rs:
        for m in SUMMARY_METRICS:
            obs.setdefault((row["region"], m), np.full(n, np.nan))[order[row["run_id"]]] = row[m]
    for row in st:
        for m in ("max_abs_side_um", "max_abs_arch_um"):
            v = row[m]
            obs.setdefault(("bore", m), np.full(n, np.nan))[order[row["run_id"]]] = np.nan if v is None else v
    return runs, obs


def maintenance_index(shots: np.ndarray, obs: dict, drop_um: float) -> int:
    """Index of the first run after the latest detected maintenance (0 if none)."""
    start = 0
    for rail in RAIL_REGIONS:
        v = obs.get((rail, "mean_um"))
        if v is None:
            continue
        for i in range(1, shots.size):
            prev = np.nanmean(v[:i][shots[:i] == shots[i - 1]])
            if shots[i] > shots[i - 1] and v[i] < prev - drop_um:
                start = max(start, i)
    return start


def _trend_rows(launcher_id, shots, obs, start, limits: MaintenanceLimits, cfg: TrendConfig):
    rows = []
    for (region, metric), v in sorted(obs.items()):
        tr = fit_trend(shots[start:], v[start:], cfg)
        lv = limits.levels_for(region, metric)
        fc = tr.forecast(lv.limit, lv.below) if lv is not None else None
        latest = v[np.isfinite(v)][-1] if np.isfinite(v).any() else np.nan
        status = tr.status if fc is None else (fc.status if tr.significant else tr.status)
        rows.append({
            "launcher_id": launcher_id, "region": region, "metric": metric,
            "rate_um_per_shot": tr.rate_um_per_shot, "n_runs": tr.n_runs,
            "rate_low_um_per_shot": tr.rate_low_um_per_shot, "rate_high_um_per_shot": tr.rate_high_um_per_shot,
            "confidence": tr.confidence, "intercept_um": tr.intercept_um, "residual_sd_um": tr.residual_sd_um,
            "p_value": tr.p_value, "significant": tr.significant,
            "first_shot_count": None if np.isnan(tr.first_shot_count) else int(tr.first_shot_count),
            "last_shot_count": None if np.isnan(tr.last_shot_count) else int(tr.last_shot_count),
            "latest_value_um": float(latest), "limit_level": "limit" if lv is not None else None,
            "threshold_um": lv.limit if lv is not None else None,
            "forecast_shot_count": fc.shots if fc else None, "forecast_low_shot_count": fc.shots_low if fc else None,
            "forecast_high_shot_count": fc.shots_high if fc else None, "status": status,
            "since_maintenance_shot_count": int(shots[start]) if shots.size else None,
        })
    return rows


def _alerts(launcher_id, runs, shots, obs, limits: MaintenanceLimits, fleet_rates: dict) -> list[Alert]:
    ids = [r["run_id"] for r in runs]
    out = []
    for (region, metric), v in sorted(obs.items()):
        lv = limits.levels_for(region, metric)
        if lv is None:
            continue
        ok = np.isfinite(v)
        thr = np.tile(lv.as_array(), (int(ok.sum()), 1))
        out += alert_episodes(launcher_id, region, metric, "level", np.array(ids)[ok], shots[ok], v[ok],
                              thr, lv.level(v[ok]))
    rl = limits.rate
    for metric in rl.metrics:
        for (region, m), v in sorted(obs.items()):
            if m != metric or limits.levels_for(region, metric) is None:
                continue
            ok = np.isfinite(v)
            idx, rates = inter_inspection_rates(shots[ok], v[ok], rl.min_shots)
            rid = np.array(ids)[ok][idx]
            sh = shots[ok][idx]
            for ref_name, levels in (("own", rl.own), ("fleet", rl.fleet)):
                if levels is None or rates.size == 0:
                    continue
                if ref_name == "own":
                    ref = np.array([np.median(np.abs(rates[:j])) if j >= 2 else np.nan for j in range(rates.size)])
                else:
                    ref = np.full(rates.size, fleet_rates.get((region, metric), np.nan))
                ref = np.maximum(ref, rl.min_rate_um_per_shot)
                thr = ref[:, None] * levels.as_array()[None, :]
                lvl = np.where(np.isfinite(thr[:, 0]) & (rates >= rl.min_rate_um_per_shot),
                               (rates[:, None] >= thr).sum(1), 0)
                out += alert_episodes(launcher_id, region, f"{metric}_rate_vs_{ref_name}", "rate", rid, sh,
                                      rates, np.nan_to_num(thr, nan=np.inf), lvl)
    return out


def grid_step_mm(runs: list[dict]) -> float:
    """The common grid's step: the runs' median trolley step (the default trolley's when none says)."""
    steps = [r["step_mm"] for r in runs if r.get("step_mm")]
    return float(np.median(steps)) if steps else TROLLEY.step_mm


def run_grid(store, run_id: str, step_mm: float):
    """A stored run's usable deviation cells (trusted, not events) on the common z grid, and its
    contour bins (``fleet_quality.run_cells`` has the rest)."""
    cells = fleet_quality.run_cells(store, run_id, step_mm)
    return cells.zgrid, cells.bins


def _epoch_results(store, launcher_id, runs, shots, obs, limits, config, fleet_rates, current: bool) -> dict:
    """Trends, findings, wear-rate map (and rate alerts) of one comparable epoch's runs
    (pipelines/epochs.py): the map and the alerts only for the ``current`` epoch."""
    start = maintenance_index(shots, obs, config.reset_drop_um)
    trends = _trend_rows(launcher_id, shots, obs, start, limits, config.trend)
    alerts = [a for a in _alerts(launcher_id, runs, shots, obs, limits, fleet_rates) if a.kind != "level"] \
        if current else []
    # the plan is the current epoch's, from the same fits as its trends (pipelines/plan.py)
    plan = plan_rows(launcher_id, runs, shots, obs, start, limits, config.trend) if current else []
    # common z grid, wear-rate map and findings
    grids: list[ZGrid] = []
    finding_rows, map_rows, event_rows, event_alerts = [], {}, [], []
    step = grid_step_mm(runs) if runs else None
    if runs:
        cells = [fleet_quality.run_cells(store, r["run_id"], step, config.change) for r in runs]
        grids, bins = [c.zgrid for c in cells], cells[-1].bins
        regions = np.asarray(bins.regions, dtype=object)
        finding_rows = fleet_quality.finding_rows(launcher_id, runs, cells, config.change)
        event_rows, event_alerts = fleet_quality.event_rows(launcher_id, runs, cells, step, config.events)
        sub = grids[start:]
        if current and len(sub) >= 1:
            rm = rate_map(sub, shots[start:], config.rate_map_min_runs)
            kk, bb = np.nonzero(rm.n_runs > 0)
            latest = grids[-1]
            k0 = int(round(rm.z_mm[0] / step))
            lat = latest.window(k0, k0 + rm.z_mm.size)
            map_rows = {"launcher_id": [launcher_id] * kk.size, "z_mm": rm.z_mm[kk], "s_mm": rm.s_mm[bb],
                        "region": regions[bins.region[bb]].tolist(), "rate_um_per_shot": rm.rate_um_per_shot[kk, bb],
                        "n_runs": rm.n_runs[kk, bb].astype(np.int64), "latest_um": lat[kk, bb]}
    return {"trends": trends, "alerts": alerts, "findings": finding_rows, "map": map_rows, "step_mm": step,
            "plan": plan, "events": event_rows, "event_alerts": event_alerts, "since": int(shots[start]) if shots.size else None}


def _fleet_table(name, rows):
    schema = FLEET_SCHEMAS[name]
    if isinstance(rows, dict):
        if not rows:
            return schema.empty_table()
        return pa.table({f.name: pa.array(rows[f.name], f.type, from_pandas=True) for f in schema}, schema=schema)
    return pa.Table.from_pylist([{f.name: r.get(f.name) for f in schema} for r in rows], schema=schema)


def compute_launcher(store, launcher_id: str, limits: MaintenanceLimits | None = None,
                     config: FleetConfig = FleetConfig()) -> tuple[dict[str, pa.Table], dict]:
    """The fleet datasets of ``launcher_id`` recomputed from its stored runs (nothing written):
    (tables by dataset name, counts for the caller). Everything that compares runs is computed per
    comparable epoch (pipelines/epochs.py); level alerts over the whole history."""
    limits = limits or load_limits(store.root)
    runs, obs = _observations(store, launcher_id)
    shots = np.array([r["shot_count"] for r in runs], float)
    epochs = comparable_epochs(store, launcher_id, runs)
    # the fleet's rate per region and metric: median over the other launchers' trends
    others = store.query("SELECT region, metric, median(rate_um_per_shot) AS r FROM wear_trends "
                         "WHERE launcher_id <> ? AND rate_um_per_shot IS NOT NULL GROUP BY region, metric",
                         [launcher_id]).to_pylist()
    fleet_rates = {(o["region"], o["metric"]): o["r"] for o in others}
    alerts = [a for a in _alerts(launcher_id, runs, shots, obs, limits, fleet_rates) if a.kind == "level"]
    trends, all_trends, finding_rows, map_rows, steps, since = [], [], [], {}, {}, {}
    event_rows, event_alerts, plan = [], [], []
    for ep in epochs:
        part = _epoch_results(store, launcher_id, *ep.take(runs, shots, obs), limits, config, fleet_rates,
                              ep.current)
        tag = {"epoch": ep.epoch, "profile_name": ep.profile_name, "bin_mm": ep.bin_mm, "current_epoch": ep.current}
        all_trends += [dict(t, **tag) for t in part["trends"]]
        finding_rows += [dict(f, epoch=ep.epoch) for f in part["findings"]]
        alerts += part["alerts"]
        event_rows += part["events"]
        event_alerts += part["event_alerts"]
        steps[ep.epoch], since[ep.epoch] = part["step_mm"], part["since"]
        if ep.current:
            trends = [dict(t, **tag) for t in part["trends"]]
            map_rows = dict(part["map"], epoch=[ep.epoch] * len(part["map"]["z_mm"])) if part["map"] else {}
            plan = part["plan"]
    alert_rows = [dict(asdict(a), message=message(a), limits_source=limits.source) for a in alerts]
    alert_rows.sort(key=lambda a: (a["status"] != "open", -LEVELS.index(a["level"]), a["region"], a["metric"]))
    alert_rows = locate_alerts(store, alert_rows)  # where: run, frame, z_mm, s_mm (pipelines/locate.py)
    # an event's alert is where the event is (its peak in the latest run that shows it)
    alert_rows += locate_findings(store, [dict(a, limits_source=limits.source, z_peak_mm=e["z_mm"],
                                               s_peak_mm=e["s_mm"]) for a, e in zip(event_alerts, event_rows)])
    tables = {"wear_trends": _fleet_table("wear_trends", trends), "alerts": _fleet_table("alerts", alert_rows),
              "events": _fleet_table("events", event_rows),
              "findings": _fleet_table("findings", locate_findings(store, finding_rows)),
              "wear_rate_map": _fleet_table("wear_rate_map", map_rows),
              "epoch_trends": _fleet_table("epoch_trends", all_trends),
              "epochs": _fleet_table("epochs", epoch_rows(launcher_id, epochs, runs, steps, since)),
              "maintenance_plan": _fleet_table("maintenance_plan", plan)}
    current = next((e.epoch for e in epochs if e.current), None)
    return tables, {"trends": len(trends), "alerts": len(alert_rows),
                    "open_alerts": sum(a["status"] == "open" for a in alert_rows), "findings": len(finding_rows),
                    "events": len(event_rows), "epochs": len(epochs), "current_epoch": current,
                    "n_runs": len(runs)}


def refresh_launcher(store, launcher_id: str, limits: MaintenanceLimits | None = None,
                     config: FleetConfig = FleetConfig()) -> dict:
    """Recompute and store the fleet datasets of ``launcher_id``. Returns counts for the caller.
    (``pipelines.freshness.refresh_one`` does the same and records the refresh state.)"""
    tables, counts = compute_launcher(store, launcher_id, limits, config)
    store.write_fleet(tables, launcher_id)
    return counts


def alert_records(store, launcher_id: str | None = None, open_only: bool = False) -> list[dict]:
    """The stored alerts as plain dicts (one per alert, open first) — the function a catalog
    (storage/catalog.py) can call to mirror them."""
    where, params = [], []
    if launcher_id:
        where.append("launcher_id = ?")
        params.append(launcher_id)
    if open_only:
        where.append("status = 'open'")
    sql = "SELECT * FROM alerts" + (" WHERE " + " AND ".join(where) if where else "")
    sql += (" ORDER BY status <> 'open', CASE level WHEN 'limit' THEN 0 WHEN 'warning' THEN 1 ELSE 2 END, "
            "launcher_id, region, metric")
    return store.query(sql, params).to_pylist()


__all__ = ["FleetConfig", "Levels", "load_limits", "compute_launcher", "refresh_launcher", "alert_records",
           "EXAMPLE_LIMITS"]


def repeatability(store, launcher_id: str, shot_count: int | None = None) -> list[dict]:
    """ICC(2,1) between repeated inspections at the same shot count (``analytics.repeatability``),
    for straightness (side_um, arch_um; targets = z nodes of the common grid) and deviation
    (targets = (z, s) cells). One row per shot count with at least two runs and quantity."""
    runs = store.query("SELECT run_id, shot_count, step_mm FROM runs WHERE launcher_id = ? "
                       "ORDER BY shot_count, started_at, run_id", [launcher_id]).to_pylist()
    # repeats are compared within one comparable epoch (pipelines/epochs.py): same profile and bins
    epoch_of = {runs[i]["run_id"]: ep.epoch for ep in comparable_epochs(store, launcher_id, runs) for i in ep.index}
    by_shot: dict[tuple[int, str], list[dict]] = {}
    for r in runs:
        by_shot.setdefault((r["shot_count"], epoch_of[r["run_id"]]), []).append(r)
    out = []
    for (sh, epoch), group in sorted(by_shot.items()):
        if len(group) < 2 or (shot_count is not None and sh != shot_count):
            continue
        step = grid_step_mm(group)
        st_grids, dev_grids = [], []
        for r in group:
            t = store.read_run_table(r["run_id"], "straightness", ["z_mm", "side_um", "arch_um"]).to_pydict()
            st_grids.append(resample_z(np.asarray(t["z_mm"], float),
                                       np.stack([np.asarray(t["side_um"], float), np.asarray(t["arch_um"], float)], 1),
                                       step, 1.0, np.array([0.0, 1.0])))
            dev_grids.append(run_grid(store, r["run_id"], step)[0])
        k0 = max(g.k0 for g in st_grids)
        k1 = min(g.k0 + g.deviation_um.shape[0] for g in st_grids)
        st = np.stack([g.window(k0, k1) for g in st_grids], axis=-1)  # (K, 2, R)
        d0 = max(g.k0 for g in dev_grids)
        d1 = min(g.k0 + g.deviation_um.shape[0] for g in dev_grids)
        dv = np.stack([g.window(d0, d1).ravel() for g in dev_grids], axis=-1)
        for q, vals in (("side_um", st[:, 0, :]), ("arch_um", st[:, 1, :]), ("deviation_um", dv)):
            try:
                res = icc(vals)
            except DegenerateFitError as exc:
                out.append({"shot_count": sh, "quantity": q, "n_runs": len(group), "n_targets": 0, "icc": None,
                            "ci_low": None, "ci_high": None, "icc_type": str(exc), "epoch": epoch})
                continue
            out.append({"shot_count": sh, "quantity": q, "n_runs": res.n_raters, "n_targets": res.n_targets,
                        "icc": res.icc, "ci_low": res.ci_low, "ci_high": res.ci_high, "icc_type": res.icc_type,
                        "epoch": epoch})
    return out
