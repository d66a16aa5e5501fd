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
from analytics.zgrid import resample_z
from sensors.trolley_geometry import TROLLEY

from . import fleet_quality
from .epochs import comparable_epochs, epoch_rows, group_epochs
from .fleet_carry import SUMMARY_METRICS, Carry, config_hash, cover, order_key, summarise_run  # noqa: F401 (SUMMARY_METRICS: re-exported)
from .fleet_fold import fold_epoch, repeat, rows_table
from .locate import locate_alerts_with, nearest_frame
from .plan import plan_rows, systematic_of, value_u95
from .settings import get_settings

EXAMPLE_LIMITS = Path(__file__).with_name("limits.example.toml")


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


def _trend_rows(launcher_id, shots, obs, start, limits: MaintenanceLimits, cfg: TrendConfig, unc: dict | None = None):
    rows = []
    for (region, metric), v in sorted(obs.items()):
        tr = fit_trend(shots[start:], v[start:], cfg, systematic_of(unc, (region, metric), start))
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
            "value_u95_um": value_u95(unc, (region, metric), int(np.flatnonzero(np.isfinite(v))[-1])
                                      if np.isfinite(v).any() else -1),
            "systematic_u95_um": tr.systematic_um if (region, metric) in (unc or {}) else None,
            "rate_systematic_um_per_shot": tr.rate_systematic_um_per_shot if (region, metric) in (unc or {}) else None,
        })
    return rows


def _alert_u95(rows: list[dict], ids: list[str], unc: dict) -> list[dict]:
    """Level alerts with their value's 95 % uncertainty (``value_u95_um``) and, when it is known, the
    message says it; a value within it of the level is said to be so (the level may not be reached)."""
    from analytics.uncertainty import within_u95

    index = {rid: i for i, rid in enumerate(ids)}
    out = []
    for a in rows:
        u = value_u95(unc, (a["region"], a["metric"]), index.get(a["run_id"], -1)) if a["kind"] == "level" else None
        if u is not None:
            note = (f"{a['value']:.0f} +- {u:.0f} um: within its uncertainty of the level"
                    if within_u95(a["value"], a["threshold"], u) else f"+- {u:.0f} um, 95 %")
            a = dict(a, message=f"{a['message']} ({note})")
        out.append(dict(a, value_u95_um=u))
    return out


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


def _median(values: list[float]) -> float:
    """The median as DuckDB's ``median`` takes it: NaN sorted last, the two middle values interpolated."""
    v = np.sort(np.asarray(values, float))
    pos = 0.5 * (v.size - 1)
    lo, hi = v[int(np.floor(pos))], v[int(np.ceil(pos))]
    return float(lo + (hi - lo) * (pos - np.floor(pos)))


def _fleet_rates(store, launcher_id: str, state) -> dict:
    """The fleet's rate per region and metric: the median over the other launchers' trends (their
    ``wear_trends`` files, read directly: a launcher's refresh never scans the whole store)."""
    vals: dict = {}
    t = store.read_fleet_all("wear_trends", state, exclude=[launcher_id],
                             columns=["launcher_id", "region", "metric", "rate_um_per_shot"]).to_pydict()
    for other, region, metric, rate in zip(t["launcher_id"], t["region"], t["metric"], t["rate_um_per_shot"]):
        if other != launcher_id and rate is not None:  # the old layout's file holds every launcher
            vals.setdefault((region, metric), []).append(rate)
    return {k: _median(v) for k, v in vals.items()}


def compute_launcher(store, launcher_id: str, limits: MaintenanceLimits | None = None,
                     config: FleetConfig = FleetConfig(), previous: bytes | None = None) -> tuple[dict, dict]:
    """The fleet datasets of ``launcher_id`` recomputed from its stored runs (nothing written): (tables
    by dataset name, with the private ``_refresh`` carry for the next refresh, and counts for the
    caller). ``previous``: the carry of the last refresh (``store.read_fleet(launcher_id, "_refresh")``;
    None: everything from the runs). Runs are read from the store's state (the snapshot inside
    ``store.snapshot()``), per run, never by a query over the whole store. Everything that compares
    runs is computed per comparable epoch (pipelines/epochs.py; the fold: pipelines/fleet_fold.py);
    level alerts over the whole history."""
    limits = limits or load_limits(store.root)
    state = store.state()
    carry = Carry.loads(previous, config_hash(config))
    known = {s.run_id: s for s in carry.runs} if carry else {}
    summaries = []
    for rid, entry in sorted((rid, e) for rid, e in state.runs.items() if e.launcher_id == launcher_id):
        s = known.get(rid)
        summaries.append(s if s is not None and s.location == str(entry.location)
                         else summarise_run(store, rid, str(entry.location), entry))
    summaries.sort(key=order_key)
    runs = [s.as_run() for s in summaries]
    shots = np.array([s.shot_count for s in summaries], float)
    obs = {}
    unc: dict = {}  # (region, metric) -> (N, 2): each run's 95 % uncertainty and its systematic part
    for i, s in enumerate(summaries):
        for key, v in s.obs.items():
            obs.setdefault(tuple(key.split("|", 1)), np.full(len(runs), np.nan))[i] = v
        for key, (total, sys) in (s.u95 or {}).items():
            unc.setdefault(tuple(key.split("|", 1)), np.full((len(runs), 2), np.nan))[i] = [
                np.nan if total is None else total, np.nan if sys is None else sys]
    epochs = group_epochs([s.epoch_key for s in summaries], [s.profile_name for s in summaries])
    fleet_rates = _fleet_rates(store, launcher_id, state)
    alerts = [a for a in _alerts(launcher_id, runs, shots, obs, limits, fleet_rates) if a.kind == "level"]
    carried = {tuple(e.key): e for e in carry.epochs} if carry else {}
    prior = store.read_fleet(launcher_id, "findings", state) if carried else None
    seen_poses: dict = {}

    def poses(run_id):
        if run_id not in seen_poses:
            t = store.read_run_table(run_id, "poses", ["frame", "z_mm"])
            z = np.asarray(t.column("z_mm").to_numpy(zero_copy_only=False), float)
            ok = np.isfinite(z)
            seen_poses[run_id] = (np.asarray(t.column("frame").to_numpy(zero_copy_only=False))[ok], z[ok])
        return seen_poses[run_id]

    trends, all_trends, findings, map_rows, steps, since, plan = [], [], [], {}, {}, {}, []
    event_rows, event_alerts, epoch_carry, reads, carried_runs = [], [], [], 0, 0
    for ep in epochs:
        e_runs, e_shots, e_obs = ep.take(runs, shots, obs)
        e_unc = ep.take(runs, shots, unc)[2]
        start = maintenance_index(e_shots, e_obs, config.reset_drop_um)
        tag = {"epoch": ep.epoch, "profile_name": ep.profile_name, "bin_mm": ep.bin_mm, "current_epoch": ep.current}
        part = [dict(t, **tag) for t in _trend_rows(launcher_id, e_shots, e_obs, start, limits, config.trend, e_unc)]
        all_trends += part
        prev = carried.get((ep.profile_sha256, ep.bin_mm))
        fold = fold_epoch(store, launcher_id, ep.epoch, [summaries[i] for i in ep.index], e_shots.astype(np.int64),
                          start, grid_step_mm(e_runs), config, prev, prior, ep.current, poses)
        carried_runs += fold.runs_carried
        findings.append(fold.findings)
        event_rows += fold.events
        event_alerts += fold.event_alerts
        epoch_carry.append(fold.carry)
        reads += fold.runs_read
        steps[ep.epoch], since[ep.epoch] = fold.carry.step_mm, int(e_shots[start]) if e_shots.size else None
        if ep.current:
            trends = part
            map_rows = dict(fold.map_rows, epoch=repeat(ep.epoch, len(fold.map_rows["z_mm"]))) if fold.map_rows else {}
            alerts += [a for a in _alerts(launcher_id, e_runs, e_shots, e_obs, limits, fleet_rates) if a.kind != "level"]
            # the plan is the current epoch's, from the same fits as its trends (pipelines/plan.py)
            plan = plan_rows(launcher_id, e_runs, e_shots, e_obs, start, limits, config.trend, e_unc)
    alert_rows = _alert_u95([dict(asdict(a), message=message(a), limits_source=limits.source) for a in alerts],
                            [r["run_id"] for r in runs], unc)
    alert_rows.sort(key=lambda a: (a["status"] != "open", -LEVELS.index(a["level"]), a["region"], a["metric"]))
    # where: run, frame, z_mm, s_mm (pipelines/locate.py), from what the fold keeps of each run
    alert_rows = locate_alerts_with(alert_rows, {s.run_id: s.extremes for s in summaries},
                                    {s.run_id: s.bows for s in summaries}, {s.run_id: s.sizes for s in summaries})
    # an event's alert is where the event is (its peak in the latest run that shows it)
    old_located, located = (carry.located if carry else {}), {}
    for a, e in zip(event_alerts, event_rows):
        key = repr(float(e["z_mm"]))
        frame = old_located.get(a["run_id"], {}).get(key, "?")
        if frame == "?":
            frame = nearest_frame(*poses(a["run_id"]), e["z_mm"])
        located.setdefault(a["run_id"], {})[key] = frame
        alert_rows.append(dict(a, limits_source=limits.source, frame=frame, z_mm=e["z_mm"], s_mm=e["s_mm"]))
    tables = {"wear_trends": rows_table("wear_trends", trends), "alerts": rows_table("alerts", alert_rows),
              "events": rows_table("events", event_rows),
              "findings": pa.concat_tables(findings).combine_chunks() if findings else rows_table("findings", []),
              "wear_rate_map": rows_table("wear_rate_map", map_rows),
              "epoch_trends": rows_table("epoch_trends", all_trends),
              "epochs": rows_table("epochs", epoch_rows(launcher_id, epochs, runs, steps, since)),
              "maintenance_plan": rows_table("maintenance_plan", plan)}
    current = next((e.epoch for e in epochs if e.current), None)
    counts = {"trends": len(trends), "alerts": len(alert_rows),
              "open_alerts": sum(a["status"] == "open" for a in alert_rows), "findings": tables["findings"].num_rows,
              "events": len(event_rows), "epochs": len(epochs), "current_epoch": current, **cover(summaries),
              "runs_read": reads, "runs_carried": carried_runs}
    tables["_refresh"] = Carry(config_hash(config), summaries, epoch_carry, located, counts).dumps()
    return tables, counts


def refresh_launcher(store, launcher_id: str, limits: MaintenanceLimits | None = None,
                     config: FleetConfig = FleetConfig()) -> dict:
    """Recompute and store the fleet datasets of ``launcher_id``. Returns counts for the caller.
    (``pipelines.freshness.refresh_one`` does the same and records the refresh state.)"""
    with store.snapshot():
        entry = store.fleet_entry(launcher_id)
        tables, counts = compute_launcher(store, launcher_id, limits, config,
                                          previous=store.read_fleet(launcher_id, "_refresh"))
    store.write_fleet(tables, launcher_id, expect=entry.version if entry else "")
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
            "launcher_id, region, metric, kind, run_id")  # a total order: the same list from every process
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
