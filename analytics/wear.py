"""Wear trends against shot count, and the shot count at which a limit is forecast to be reached.

For one launcher, region and metric (``p99_um`` of the upper rail, say) the values of the runs
``y_i`` at shot counts ``x_i`` are fitted by a straight line ``y = a + r x``:

- the **rate** ``r`` (um/shot) and its confidence interval are the Theil-Sen estimate
  (``scipy.stats.theilslopes``: the median of the pairwise slopes, robust to one bad inspection)
  and its interval at ``confidence`` (default 0.90);
- the fit is **significant** when there are at least ``min_runs`` (3) runs at two or more shot counts
  and the least-squares slope differs from zero by the two-sided t-test at ``alpha`` (0.05)
  (``scipy.stats.linregress``; its p-value is reported as ``p_value``);
- the **forecast** shot count for a threshold ``L`` is where the line reaches it,
  ``x* = (L - a) / r`` (only when the line moves towards ``L`` and ``x*`` lies beyond the last run),
  and its **prediction interval** is the inverse prediction (calibration) interval: the shot counts
  where the line's prediction band for a new inspection,
  ``a + r x +- t_{(1+c)/2, n-2} s sqrt(1 + 1/n + (x - xbar)^2 / Sxx)``, with ``s`` the residual
  standard deviation about the Theil-Sen line, crosses ``L``. When the band never leaves ``L``
  on one side the bound is open (``inf``).

Too little data (fewer than ``min_runs`` runs, one shot count only) or a non-significant slope
gives no forecast, and ``status`` says why.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError


@dataclass(frozen=True)
class TrendConfig:
    """Trend fit settings: ``confidence`` of the rate interval and the forecast's prediction interval,
    ``alpha`` of the slope significance test, ``min_runs`` before any forecast."""

    confidence: float = 0.90
    alpha: float = 0.05
    min_runs: int = 3

    def __post_init__(self):
        if not 0 < self.confidence < 1:
            raise ConfigError(f"expected a value in (0, 1), got {self.confidence}", field="trend.confidence")
        if not 0 < self.alpha < 1:
            raise ConfigError(f"expected a value in (0, 1), got {self.alpha}", field="trend.alpha")
        if self.min_runs < 3:
            raise ConfigError(f"expected at least 3, got {self.min_runs}", field="trend.min_runs")


@dataclass(frozen=True)
class Forecast:
    """Shot count at which ``threshold`` is forecast to be reached, with its prediction interval
    (``shots_low``, ``shots_high``; ``inf`` when open). NaN shots when it is not forecast; ``status``
    says why."""

    threshold: float
    shots: float
    shots_low: float
    shots_high: float
    status: str


@dataclass(frozen=True)
class Trend:
    """Straight-line trend of a metric against shot count.

    ``rate_um_per_shot`` with its interval ``rate_low``/``rate_high`` at ``confidence``;
    ``intercept_um``; ``residual_sd_um``; ``p_value`` of the least-squares slope t-test;
    ``n_runs``; ``significant``; ``status`` ('ok' or why not)."""

    rate_um_per_shot: float
    rate_low_um_per_shot: float
    rate_high_um_per_shot: float
    intercept_um: float
    residual_sd_um: float
    p_value: float
    n_runs: int
    first_shot_count: float
    last_shot_count: float
    confidence: float
    significant: bool
    status: str
    _x: tuple = ()
    _y: tuple = ()

    def predict_um(self, shots) -> np.ndarray:
        return self.intercept_um + self.rate_um_per_shot * np.asarray(shots, float)

    def prediction_band_um(self, shots) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper prediction bound (um) of a new inspection at ``shots`` (same confidence)."""
        from scipy import stats

        x = np.asarray(self._x, float)
        n = x.size
        xs = np.asarray(shots, float)
        if n < 3 or not np.isfinite(self.rate_um_per_shot):
            nan = np.full(xs.shape, np.nan)
            return nan, nan
        t = stats.t.ppf(0.5 * (1 + self.confidence), n - 2)
        sxx = float(((x - x.mean()) ** 2).sum())
        half = t * self.residual_sd_um * np.sqrt(1 + 1 / n + (xs - x.mean()) ** 2 / sxx)
        y = self.predict_um(xs)
        return y - half, y + half

    def forecast(self, threshold: float) -> Forecast:
        """Shot count at which the trend reaches ``threshold`` (um), with its prediction interval."""
        nan = float("nan")
        if not self.significant:
            return Forecast(threshold, nan, nan, nan, f"no forecast: {self.status}")
        a, r = self.intercept_um, self.rate_um_per_shot
        if r == 0 or (threshold - a) / r <= self.last_shot_count:
            last = self.predict_um(self.last_shot_count)
            if (r > 0 and last >= threshold) or (r < 0 and last <= threshold):
                return Forecast(threshold, nan, nan, nan, "already reached")
            return Forecast(threshold, nan, nan, nan, "not approaching the threshold")
        from scipy import stats

        x = np.asarray(self._x, float)
        n = x.size
        xbar = x.mean()
        sxx = float(((x - xbar) ** 2).sum())
        t = stats.t.ppf(0.5 * (1 + self.confidence), n - 2)
        k = (t * self.residual_sd_um) ** 2
        d = a - threshold
        # (d + r x)^2 = k (1 + 1/n + (x - xbar)^2 / Sxx), a quadratic A x^2 + B x + C = 0
        qa = r * r - k / sxx
        qb = 2 * r * d + 2 * k * xbar / sxx
        qc = d * d - k * (1 + 1 / n) - k * xbar * xbar / sxx
        x_star = -d / r
        disc = qb * qb - 4 * qa * qc
        lo, hi = nan, float("inf")
        if qa > 0 and disc >= 0:
            roots = sorted(((-qb - np.sqrt(disc)) / (2 * qa), (-qb + np.sqrt(disc)) / (2 * qa)))
            lo, hi = roots
        elif disc >= 0 and qa != 0:
            roots = sorted(((-qb - np.sqrt(disc)) / (2 * qa), (-qb + np.sqrt(disc)) / (2 * qa)))
            lo = roots[0] if roots[0] <= x_star else roots[1]
        else:
            lo = float("-inf")
        return Forecast(threshold, float(x_star), float(lo), float(hi), "ok")


def fit_trend(shots, values, config: TrendConfig = TrendConfig()) -> Trend:
    """Trend of ``values`` (N,) um against ``shots`` (N,) (one entry per run; repeats at one shot
    count are separate entries). Non-finite values are ignored."""
    from scipy import stats

    x = np.asarray(shots, dtype=float)
    y = np.asarray(values, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"shots and values must both have shape (N,), got {x.shape} and {y.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    n = int(x.size)
    nan = float("nan")
    first = float(x.min()) if n else nan
    last = float(x.max()) if n else nan
    if n < 2 or np.unique(x).size < 2:
        return Trend(nan, nan, nan, nan, nan, nan, n, first, last, config.confidence, False,
                     f"too little data: {n} run(s) at {np.unique(x).size} shot count(s); a rate needs 2 shot counts",
                     tuple(x), tuple(y))
    ts = stats.theilslopes(y, x, alpha=config.confidence)
    rate, icpt = float(ts.slope), float(ts.intercept)
    resid = y - (icpt + rate * x)
    sd = float(np.sqrt((resid ** 2).sum() / (n - 2))) if n > 2 else nan
    if n < config.min_runs:
        return Trend(rate, float(ts.low_slope), float(ts.high_slope), icpt, sd, nan, n, first, last,
                     config.confidence, False,
                     f"too little data: {n} run(s); a forecast needs at least {config.min_runs}", tuple(x), tuple(y))
    lr = stats.linregress(x, y)
    p = float(lr.pvalue)
    sig = bool(p < config.alpha)
    status = "ok" if sig else f"rate not significant (t-test p = {p:.3g} >= {config.alpha})"
    return Trend(rate, float(ts.low_slope), float(ts.high_slope), icpt, sd, p, n, first, last,
                 config.confidence, sig, status, tuple(x), tuple(y))
