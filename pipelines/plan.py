"""The ``maintenance_plan`` fleet dataset (one row per launcher, region and metric with limits): the
current level, the forecast shot count to each level with its 90 % interval, urgency and the
suggested next inspection (the rules: ``analytics/plan.py``). Filled by the fleet refresh
(``pipelines.fleet.refresh_launcher``) from the same fits as ``wear_trends``; read by ``bore plan``
and the report's first table (:func:`launcher_plan`)."""
from __future__ import annotations

import math

import numpy as np

from analytics.limits import MaintenanceLimits
from analytics.plan import PlanItem, inspection_cadence_shots, plan_item, urgency_key
from analytics.wear import TrendConfig, fit_trend

__all__ = ["plan_rows", "value_u95", "systematic_of", "launcher_plan", "next_inspection_of", "forecast_text", "reached",
           "HORIZON_X"]

#: Forecasts beyond this many times the latest shot count are shown as ``> N`` (a straight line
#: carried that far past the inspections says only "not soon"; the view keeps the number).
HORIZON_X = 10


def value_u95(unc: dict | None, key: tuple, i: int) -> float | None:
    """The 95 % uncertainty of run ``i``'s value of ``key`` (region, metric), else its systematic part,
    else None. ``unc[key]`` (N, 2): whole, systematic."""
    u = (unc or {}).get(key)
    if u is None or i < 0:
        return None
    for v in u[i]:
        if np.isfinite(v):
            return float(v)
    return None


def systematic_of(unc: dict | None, key: tuple, start: int = 0):
    """The runs' systematic bounds of ``key`` from run ``start`` on (None when none is known)."""
    u = (unc or {}).get(key)
    return None if u is None else u[start:, 1]


def _row(launcher_id: str, urgency: int, item: PlanItem, run_id: str, start_shots: int,
         u95: float | None = None) -> dict:
    tr, nf = item.trend, item.next_forecast
    row = {"launcher_id": launcher_id, "urgency": urgency, "region": item.region, "metric": item.metric,
           "run_id": run_id, "shot_count": item.shot_count, "value_um": item.value_um, "level": item.level,
           "next_level": item.next_level, "rate_um_per_shot": tr.rate_um_per_shot,
           "rate_low_um_per_shot": tr.rate_low_um_per_shot, "rate_high_um_per_shot": tr.rate_high_um_per_shot,
           "next_level_shot_count": nf.shot_count if nf else math.nan,
           "next_level_low_shot_count": nf.low_shot_count if nf else math.nan,
           "next_level_high_shot_count": nf.high_shot_count if nf else math.nan,
           "forecast_status": nf.status if nf else "limit reached",
           "next_inspection_shot_count": item.next_inspection_shot_count,
           "next_inspection_rule": item.next_inspection_rule, "since_maintenance_shot_count": start_shots,
           "n_runs": tr.n_runs, "value_u95_um": u95}
    for f in item.forecasts:
        row.update({f"{f.level}_um": f.threshold_um, f"{f.level}_shot_count": f.shot_count,
                    f"{f.level}_low_shot_count": f.low_shot_count, f"{f.level}_high_shot_count": f.high_shot_count})
    return row


def plan_rows(launcher_id: str, runs: list[dict], shots: np.ndarray, obs: dict, start: int,
              limits: MaintenanceLimits, cfg: TrendConfig, unc: dict | None = None) -> list[dict]:
    """The plan's rows, most urgent first: ``runs`` in inspection order, ``shots`` their shot counts,
    ``obs[(region, metric)]`` the values per run, ``start`` the first run since the last maintenance,
    ``unc[(region, metric)]`` (N, 2) each run's 95 % uncertainty and its systematic part (optional;
    the same inputs and fit as ``wear_trends``: forecasts widened by the systematic part)."""

    if not runs:
        return []
    cadence = inspection_cadence_shots(shots)
    items = []
    for (region, metric), v in sorted(obs.items()):
        lv = limits.levels_for(region, metric)
        if lv is None:
            continue
        tr = fit_trend(shots[start:], v[start:], cfg, systematic_of(unc, (region, metric), start))
        ok = np.isfinite(v)
        latest = float(v[ok][-1]) if ok.any() else math.nan
        last = int(np.flatnonzero(ok)[-1]) if ok.any() else -1
        run_id = runs[last]["run_id"] if ok.any() else runs[-1]["run_id"]
        items.append((plan_item(region, metric, tr, lv, latest, int(shots[-1]), cadence), run_id,
                      value_u95(unc, (region, metric), last)))
    items.sort(key=lambda it: urgency_key(it[0]))
    return [_row(launcher_id, i, item, rid, int(shots[start]), u) for i, (item, rid, u) in enumerate(items, 1)]


def launcher_plan(store, launcher_id: str | None = None) -> list[dict]:
    """The stored plan rows (of one launcher, or every launcher), most urgent first."""
    where, params = ("WHERE launcher_id = ? ", [launcher_id]) if launcher_id else ("", [])
    return store.query(f"SELECT * FROM maintenance_plan {where}ORDER BY launcher_id, urgency", params).to_pylist()


def next_inspection_of(rows: list[dict]) -> tuple[float, str] | None:
    """The launcher's suggested next inspection: the earliest of its rows', with that row's rule and
    what it is about; None without rows or suggestions."""
    best = [r for r in rows if r["next_inspection_shot_count"] is not None
            and math.isfinite(r["next_inspection_shot_count"])]
    if not best:
        return None
    r = min(best, key=lambda r: (r["next_inspection_shot_count"], r["urgency"]))
    return r["next_inspection_shot_count"], f"{r['region']} {r['metric']}: {r['next_inspection_rule']}"



def reached(row: dict, level: str) -> bool:
    """True if the plan row's current level is ``level`` or beyond."""
    order = ("none", "watch", "warning", "limit")
    return order.index(row["level"]) >= order.index(level)


def forecast_text(shots, low, high, is_reached: bool = False, horizon: float = math.inf,
                  thousands: bool = False) -> str:
    """A forecast as ``3225 [3000-3482]`` (``3,225 [3,000-3,482]`` with ``thousands``; ``open`` for an
    open bound), ``reached``, ``> N`` beyond ``horizon``, or ``-`` when there is none."""
    if is_reached:
        return "reached"
    if shots is None or not math.isfinite(shots):
        return "-"
    f = "{:,.0f}" if thousands else "{:.0f}"
    if shots > horizon:
        return "> " + f.format(horizon)

    def one(v):
        if v is None or math.isnan(v):
            return "?"
        return "open" if math.isinf(v) else f.format(v)
    return f"{f.format(shots)} [{one(low)}-{one(high)}]"
