"""Maintenance limits and alerts.

Maintenance limits come from a TOML document (see ``pipelines/limits.example.toml``) with three levels,
``watch`` < ``warning`` < ``limit``, for

- a region's metric (``[regions.upper_rail] p99_um = {watch = 250, warning = 350, limit = 500}``):
  wear metrics alert when the value is at or above the level; metrics whose levels are negative
  (``min_um`` of an insulator: deposit) alert at or below;
- straightness (``[straightness] max_abs_side_um = {...}``, ``max_abs_arch_um``), region ``bore``;
- the bore's size (``[size] height_change_um = {...}``, the metrics of
  ``analytics.boresize.SIZE_METRICS``: height and width against the design), region ``bore``;
- rate of change (``[rate]``): between two consecutive inspections (at least ``min_shots`` apart)
  a metric's rate (um/shot) compared with the launcher's own earlier rates (median) and the fleet's
  (median rate of the other launchers), as a ratio (``own = {watch = 2, ...}``). Rates below
  ``min_rate_um_per_shot`` never alert.

:func:`alert_episodes` turns a history of values into alerts: an alert opens at the first
inspection at or beyond the ``watch`` level, carries the level, value and threshold of its latest
inspection, and **clears** at the first later inspection back within all levels (after maintenance).
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, field

import numpy as np

from .boresize import SIZE_METRICS
from .errors import ConfigError

__all__ = ["LEVELS", "STRAIGHTNESS_METRICS", "Levels", "RateLimits", "MaintenanceLimits", "Alert", "alert_episodes",
           "inter_inspection_rates", "message"]

LEVELS = ("watch", "warning", "limit")
STRAIGHTNESS_METRICS = ("max_abs_side_um", "max_abs_arch_um")


@dataclass(frozen=True)
class Levels:
    """Thresholds of the three levels, in the metric's unit; ``below`` when exceeding means going lower."""

    watch: float
    warning: float
    limit: float

    @property
    def below(self) -> bool:
        return self.limit < 0

    def as_array(self) -> np.ndarray:
        return np.array([self.watch, self.warning, self.limit], float)

    def level(self, values) -> np.ndarray:
        """0 within limits, 1 watch, 2 warning, 3 limit, per value; NaN values are 0."""
        v = np.asarray(values, float)[..., None]
        t = self.as_array()
        hit = (v <= t) if self.below else (v >= t)
        return np.where(np.isnan(v[..., 0]), 0, hit.sum(-1))

    @classmethod
    def parse(cls, doc, where: str) -> "Levels":
        if not isinstance(doc, dict) or set(doc) != set(LEVELS):
            raise ConfigError(f"expected a table with exactly {', '.join(LEVELS)}, got {doc!r}", field=where)
        try:
            w, g, lim = (float(doc[k]) for k in LEVELS)
        except (TypeError, ValueError):
            raise ConfigError(f"expected numbers, got {doc!r}", field=where) from None
        ok = (w >= g >= lim) if lim < 0 else (w <= g <= lim)
        if not ok:
            raise ConfigError("expected watch, warning, limit in order towards the limit, got "
                              f"{w}, {g}, {lim}", field=where)
        return cls(w, g, lim)


@dataclass(frozen=True)
class RateLimits:
    metrics: tuple[str, ...] = ("p99_um",)
    min_shots: int = 50
    min_rate_um_per_shot: float = 0.02
    own: Levels | None = None
    fleet: Levels | None = None


@dataclass(frozen=True)
class MaintenanceLimits:
    """All limits: ``regions[region][metric]``, ``straightness[metric]``, ``size[metric]`` and ``rate``."""

    regions: dict = field(default_factory=dict)
    straightness: dict = field(default_factory=dict)
    rate: RateLimits = RateLimits()
    source: str = ""
    size: dict = field(default_factory=dict)

    @classmethod
    def from_dict(cls, doc: dict, source: str = "") -> "MaintenanceLimits":
        known = {"regions", "straightness", "size", "rate", "about"}
        extra = set(doc) - known
        if extra:
            raise ConfigError(f"unknown section(s) {sorted(extra)}; expected {sorted(known)}", file=source or None)
        try:
            regions = {r: {m: Levels.parse(v, f"regions.{r}.{m}") for m, v in ms.items()}
                       for r, ms in doc.get("regions", {}).items()}
            st = {m: Levels.parse(v, f"straightness.{m}") for m, v in doc.get("straightness", {}).items()}
            bad = set(st) - set(STRAIGHTNESS_METRICS)
            if bad:
                raise ConfigError(f"unknown metric(s) {sorted(bad)}; expected {list(STRAIGHTNESS_METRICS)}",
                                  field="straightness")
            size = {m: Levels.parse(v, f"size.{m}") for m, v in doc.get("size", {}).items()}
            bad = set(size) - set(SIZE_METRICS)
            if bad:
                raise ConfigError(f"unknown metric(s) {sorted(bad)}; expected {list(SIZE_METRICS)}", field="size")
            r = doc.get("rate", {})
            unknown = set(r) - {"metrics", "min_shots", "min_rate_um_per_shot", "own", "fleet"}
            if unknown:
                raise ConfigError(f"unknown key(s) {sorted(unknown)}", field="rate")
            rate = RateLimits(tuple(r.get("metrics", ("p99_um",))), int(r.get("min_shots", 50)),
                              float(r.get("min_rate_um_per_shot", 0.02)),
                              Levels.parse(r["own"], "rate.own") if "own" in r else None,
                              Levels.parse(r["fleet"], "rate.fleet") if "fleet" in r else None)
        except ConfigError as exc:
            raise exc.with_file(source) if source else exc
        except AttributeError:
            raise ConfigError("expected tables of metrics per region", file=source or None) from None
        return cls(regions, st, rate, source, size)

    @classmethod
    def from_toml(cls, text: str, source: str = "") -> "MaintenanceLimits":
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"not valid TOML: {exc}", file=source or None) from None
        return cls.from_dict(doc, source)

    def levels_for(self, region: str, metric: str) -> Levels | None:
        if region == "bore":
            return self.straightness.get(metric) or self.size.get(metric)
        return self.regions.get(region, {}).get(metric)


@dataclass(frozen=True)
class Alert:
    """One alert episode. ``level``/``value``/``threshold``/``run_id``/``shot_count`` are those of its
    latest inspection; ``raised_*`` of its first; ``cleared_*`` of the inspection that cleared it."""

    launcher_id: str
    region: str
    metric: str
    kind: str  # 'level' or 'rate'
    level: str
    value: float
    threshold: float
    run_id: str
    shot_count: int
    raised_run_id: str
    raised_shot_count: int
    max_level: str
    status: str  # 'open' or 'cleared'
    cleared_run_id: str | None
    cleared_shot_count: int | None
    cleared_value: float | None


def alert_episodes(launcher_id: str, region: str, metric: str, kind: str, run_ids, shots, values,
                   thresholds: np.ndarray, levels: np.ndarray) -> list[Alert]:
    """Alerts over one history, in inspection order: ``run_ids``, ``shots``, ``values`` (N,),
    ``thresholds`` (N, 3) of watch/warning/limit at each inspection, ``levels`` (N,) 0..3."""
    out, start = [], None
    n = len(run_ids)
    lv = np.asarray(levels, int)
    for i in range(n + 1):
        on = i < n and lv[i] > 0
        if on and start is None:
            start = i
        if not on and start is not None:
            last = i - 1
            cleared = i < n
            mx = int(lv[start:i].max())
            li = int(lv[last])
            out.append(Alert(launcher_id, region, metric, kind, LEVELS[li - 1], float(values[last]),
                             float(thresholds[last][li - 1]), str(run_ids[last]), int(shots[last]),
                             str(run_ids[start]), int(shots[start]), LEVELS[mx - 1],
                             "cleared" if cleared else "open", str(run_ids[i]) if cleared else None,
                             int(shots[i]) if cleared else None, float(values[i]) if cleared else None))
            start = None
    return out


def inter_inspection_rates(shots, values, min_shots: int):
    """Rates (um/shot) between consecutive distinct shot counts at least ``min_shots`` apart, using
    the mean value at each shot count. Returns (index of the later shot count's last run, rate) arrays
    into the inputs (sorted by shot count)."""
    x = np.asarray(shots, float)
    y = np.asarray(values, float)
    uniq = np.unique(x)
    means = np.array([np.nanmean(y[x == u]) for u in uniq])
    last_idx = np.array([np.flatnonzero(x == u)[-1] for u in uniq])
    idx, rates, prev = [], [], 0
    for j in range(1, uniq.size):
        if uniq[j] - uniq[prev] >= min_shots:
            idx.append(last_idx[j])
            rates.append((means[j] - means[prev]) / (uniq[j] - uniq[prev]))
            prev = j
    return np.array(idx, int), np.array(rates, float)


def message(a: Alert, unit: str = "um") -> str:
    """One sentence a maintenance planner understands."""
    where = a.region.replace("_", " ")
    if a.region == "bore":
        where = "the bore's size" if a.metric.startswith(("height_", "width_")) else "the bore's straightness"
    what = {"p99_um": "wear depth (99th percentile)", "mean_um": "mean wear", "max_um": "deepest wear",
            "min_um": "deposit or foreign body (lowest point)", "p01_um": "deposit (1st percentile)",
            "max_abs_side_um": "side (horizontal) bow", "max_abs_arch_um": "arch (vertical) bow",
            **{f"{m}_change_um": f"{m} opened against the design (95th percentile)" for m in ("height", "width")},
            **{f"{m}_mean_change_um": f"mean {m} change against the design" for m in ("height", "width")},
            **{f"{m}_p05_change_um": f"{m} closed against the design (5th percentile)" for m in ("height", "width")},
            }.get(a.metric, a.metric)
    if a.kind == "rate":
        base, _, ref = a.metric.partition("_rate_vs_")
        what = {"p99_um": "wear depth (99th percentile)", "mean_um": "mean wear"}.get(base, base)
        ref = "the launcher's own earlier rate" if ref == "own" else "the fleet's rate"
        text = (f"{a.launcher_id} {where}: {what} grew at {a.value:.3f} um/shot up to {a.shot_count} shots "
                f"(run {a.run_id}), over the {a.level.upper()} level of {a.threshold:.3f} um/shot set by {ref}")
    else:
        rel = "below" if a.threshold < 0 else "over"
        text = (f"{a.launcher_id} {where}: {what} {a.value:.0f} {unit} at {a.shot_count} shots (run {a.run_id}) "
                f"is {rel} the {a.level.upper()} level of {a.threshold:.0f} {unit}")
    if a.status == "cleared":
        text += f"; cleared by run {a.cleared_run_id} at {a.cleared_shot_count} shots ({a.cleared_value:.3g}, within limits)"
    elif a.raised_run_id != a.run_id:
        text += f"; open since run {a.raised_run_id} at {a.raised_shot_count} shots"
    return text
