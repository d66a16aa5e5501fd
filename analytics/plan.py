"""The maintenance plan: for each region and metric with maintenance limits, when each level is
forecast to be reached, which comes first, and when to inspect next.

For one launcher, region and metric (a :class:`~analytics.wear.Trend` fitted since the last
maintenance, its :class:`~analytics.limits.Levels` and the value of the latest inspection):

- the **current level** is the level of the latest inspection's value (as the alerts judge it:
  ``none``, ``watch``, ``warning`` or ``limit``) and the **next level** the first one above it;
- the **forecast** to each level not yet reached is the trend's :meth:`Trend.forecast` of that
  level's threshold: the shot count where the fitted line reaches it, with its 90 % prediction
  interval (the same calculation ``wear_trends`` gives for the ``limit`` level, so the two agree
  exactly); a level already reached has none;
- **urgency** orders the items: a higher current level first; then the earliest shot count at which
  the next level may plausibly be reached (the interval's lower end, else the forecast itself); items
  without a forecast last (:func:`urgency_key`);
- the **suggested next inspection** (:func:`next_inspection`) follows one rule: the usual interval
  between inspections (the median gap between shot counts) after the latest one; sooner when the next
  level may be reached before that, namely at the earliest plausible shot count of it (the lower
  end of its 90 % interval: by then the chance that it has been reached is about 5 %), but never
  sooner than a quarter of the usual interval (an inspection is not repeated at once because the
  interval reaches back to the latest one); at once when the limit is reached. Rounded down to 10 shots.

Pure functions of arrays and dataclasses; no I/O.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .limits import LEVELS, Levels
from .wear import Trend

__all__ = ["LevelForecast", "PlanItem", "plan_item", "urgency_key", "next_inspection", "inspection_cadence_shots",
           "ROUND_SHOTS", "MIN_INTERVAL_FRACTION"]

#: Suggested inspection shot counts are rounded down to a multiple of this.
ROUND_SHOTS = 10
#: The soonest next inspection, as a fraction of the usual interval after the latest one.
MIN_INTERVAL_FRACTION = 0.25


@dataclass(frozen=True)
class LevelForecast:
    """Forecast shot count to one level (``watch``, ``warning`` or ``limit``): ``shot_count`` with its
    prediction interval ``low_shot_count``..``high_shot_count`` (``inf`` = open, NaN = none);
    ``status`` 'ok', 'reached' (the latest inspection is at or beyond it) or why there is none."""

    level: str
    threshold_um: float
    shot_count: float
    low_shot_count: float
    high_shot_count: float
    status: str


@dataclass(frozen=True)
class PlanItem:
    """One region and metric of the plan (see the module docstring)."""

    region: str
    metric: str
    value_um: float
    shot_count: int
    level: str                      # current level: none, watch, warning, limit
    next_level: str | None          # None when the limit is reached
    forecasts: tuple[LevelForecast, ...]
    trend: Trend
    next_inspection_shot_count: float
    next_inspection_rule: str

    def forecast(self, level: str) -> LevelForecast:
        return self.forecasts[LEVELS.index(level)]

    @property
    def next_forecast(self) -> LevelForecast | None:
        return self.forecast(self.next_level) if self.next_level else None

    @property
    def earliest_shot_count(self) -> float:
        """The earliest plausible shot count of the next level: the interval's lower end (the latest
        inspection when that lies before it), else the forecast; ``inf`` when there is none."""
        f = self.next_forecast
        if f is None:
            return float(self.shot_count)
        if f.status != "ok":
            # the fitted line is past the level while the latest inspection is not: due now
            return float(self.shot_count) if f.status.startswith("the trend line is past it") else math.inf
        lo = f.low_shot_count
        if math.isfinite(lo):
            return max(lo, float(self.shot_count))
        return float(self.shot_count) if lo == -math.inf else f.shot_count


def _level_name(levels: Levels, value: float) -> str:
    i = int(levels.level(value))
    return "none" if i == 0 else LEVELS[i - 1]


def inspection_cadence_shots(shot_counts) -> float:
    """The usual interval between inspections: the median gap between consecutive distinct shot
    counts (NaN with fewer than two)."""
    u = np.unique(np.asarray(shot_counts, float)[np.isfinite(np.asarray(shot_counts, float))])
    return float(np.median(np.diff(u))) if u.size >= 2 else float("nan")


def next_inspection(current_shot_count: float, level: str, next_level: str | None, earliest_shot_count: float,
                    cadence_shots: float) -> tuple[float, str]:
    """Suggested shot count of the next inspection and the rule that gave it: the usual interval
    after the latest inspection, or sooner, at the earliest plausible shot count of the next level
    (the lower end of its 90 % interval), but not sooner than a quarter of the usual interval; at once
    when the limit is reached. Rounded down to :data:`ROUND_SHOTS`."""
    cur = float(current_shot_count)

    def rounded(x: float) -> float:
        return float(max(cur, math.floor(x / ROUND_SHOTS) * ROUND_SHOTS))

    if level == "limit" or next_level is None:
        return cur, "limit reached: act before firing on"
    has_cadence = math.isfinite(cadence_shots)
    by_cadence = cur + cadence_shots if has_cadence else math.inf
    if math.isfinite(earliest_shot_count) and earliest_shot_count < by_cadence:
        soonest = cur + (MIN_INTERVAL_FRACTION * cadence_shots if has_cadence else 0.0)
        if earliest_shot_count > soonest:
            return rounded(earliest_shot_count), (f"before {next_level} may be reached "
                                                  f"({earliest_shot_count:,.0f} shots, 90 % interval)")
        if has_cadence:
            return rounded(soonest), (f"{next_level} may be reached within a quarter interval "
                                      f"(90 % interval): inspect after {MIN_INTERVAL_FRACTION * cadence_shots:,.0f} shots")
        return cur, f"{next_level} may already be reached (90 % interval): inspect now"
    if has_cadence:
        return rounded(by_cadence), f"the usual interval of {cadence_shots:,.0f} shots"
    return float("nan"), "one inspection so far: no interval yet"


def plan_item(region: str, metric: str, trend: Trend, levels: Levels, value_um: float, current_shot_count: int,
              cadence_shots: float) -> PlanItem:
    """The plan of one region and metric: ``trend`` (fitted since the last maintenance), its
    ``levels``, the latest inspection's ``value_um`` and the launcher's ``current_shot_count``."""
    level = "none" if not np.isfinite(value_um) else _level_name(levels, value_um)
    reached = 0 if level == "none" else LEVELS.index(level) + 1
    forecasts = []
    for i, (name, thr) in enumerate(zip(LEVELS, levels.as_array())):
        nan = float("nan")
        if i < reached:
            forecasts.append(LevelForecast(name, float(thr), nan, nan, nan, "reached"))
            continue
        f = trend.forecast(float(thr), levels.below)
        status = "the trend line is past it, the latest inspection not yet" if f.status == "already reached" else f.status
        forecasts.append(LevelForecast(name, float(thr), f.shots, f.shots_low, f.shots_high, status))
    next_level = LEVELS[reached] if reached < len(LEVELS) else None
    item = PlanItem(region, metric, float(value_um), int(current_shot_count), level, next_level, tuple(forecasts),
                    trend, float("nan"), "")
    shots, rule = next_inspection(current_shot_count, level, next_level, item.earliest_shot_count, cadence_shots)
    return PlanItem(region, metric, float(value_um), int(current_shot_count), level, next_level, tuple(forecasts),
                    trend, shots, rule)


def urgency_key(item: PlanItem) -> tuple:
    """Sort key, most urgent first: higher current level, then the earliest plausible shot count of
    the next level, then the forecast itself, then region and metric (items without a forecast last)."""
    rank = 0 if item.level == "none" else LEVELS.index(item.level) + 1
    f = item.next_forecast
    point = f.shot_count if f is not None and np.isfinite(f.shot_count) else math.inf
    return (-rank, item.earliest_shot_count, point, item.region, item.metric)
