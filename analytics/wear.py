"""Wear trends against shot count, and the shot count at which a limit is forecast to be reached.

For one launcher, region and metric (``p99_um`` of the upper rail, say) the values of the runs
``y_i`` at shot counts ``x_i`` are fitted by a straight line ``y = a + r x``:

- the **rate** ``r`` (um/shot) and its confidence interval are the Theil-Sen estimate
  (:func:`theil_sen`: the median of the pairwise slopes, robust to one bad inspection) and Sen's
  interval at ``confidence`` (default 0.90), Sen (1968) eq. 2.6;
- the fit is **significant** when there are at least ``min_runs`` (3) runs at two or more shot counts
  and the least-squares slope differs from zero by the two-sided t-test at ``alpha`` (0.05)
  (:func:`least_squares_slope`; its p-value is reported as ``p_value``);
- the **forecast** shot count for a threshold ``L`` is where the line reaches it,
  ``x* = (L - a) / r`` (only when the line moves towards ``L`` and ``x*`` lies beyond the last run),
  and its **prediction interval** is the inverse prediction (calibration) interval: the shot counts
  where the line's prediction band for a new inspection,
  ``a + r x +- t_{(1+c)/2, n-2} s sqrt(1 + 1/n + (x - xbar)^2 / Sxx)``, with ``s`` the residual
  standard deviation about the Theil-Sen line, crosses ``L``. When the band never leaves ``L``
  on one side the bound is open (``inf``).

Too little data (fewer than ``min_runs`` runs, one shot count only) or a non-significant slope
gives no forecast, and ``status`` says why.

**Systematic uncertainty** (optional, ``systematic_um`` (N,) of :func:`fit_trend`: each run's 95 %
bound of the part of its value that does not average down, the pose's split bound,
:mod:`analytics.uncertainty`). A run's value may be off by up to ``b_i``, fully correlated within the
run, arbitrarily between runs (or the same fraction of ``b_i`` in every run). The rate moves by at
most ``sum |w_i| b_i`` (``w_i = (x_i - xbar) / Sxx``, the least-squares weights), added to both ends of
Sen's interval (``rate_systematic_um_per_shot``). A forecast's interval is widened to where the
prediction band reaches ``L - b`` and ``L + b``, ``b`` the latest run's bound: the true value
reaches ``L`` while the measured one is within ``b`` of it. The central forecast is unchanged. Zeros
or none: as without.

The statistics are written here in NumPy over ``scipy.special`` (normal quantile ``ndtri``, Student
t ``stdtr``/``stdtrit``), the same functions ``scipy.stats`` calls, and tested against
``scipy.stats.theilslopes``, ``linregress`` and ``t.ppf`` to 1e-10 (``scipy.stats`` itself takes
0.6-1.3 s to import, a third of a whole ``bore ingest``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError

__all__ = ["TrendConfig", "Forecast", "Trend", "fit_trend", "TheilSen", "theil_sen", "LeastSquaresSlope",
           "least_squares_slope", "t_quantile", "systematic_rate_bound"]


@dataclass(frozen=True)
class TheilSen:
    """Theil-Sen line ``y = intercept + slope x`` and Sen's interval ``low_slope``..``high_slope``."""

    slope: float
    intercept: float
    low_slope: float
    high_slope: float


def _tie_term(v: np.ndarray) -> float:
    """sum over groups of t tied values of t (t - 1) (2 t + 5) (Sen 1968, eq. 2.6)."""
    _, t = np.unique(v, return_counts=True)
    t = t[t > 1].astype(float)
    return float((t * (t - 1) * (2 * t + 5)).sum())


def theil_sen(x, y, confidence: float = 0.95) -> TheilSen:
    """Theil-Sen slope (median of the slopes of all pairs with distinct x), intercept
    ``median(y) - slope median(x)``, and the slope's interval at ``confidence`` by Sen (1968)
    eq. 2.6: with N pairwise slopes sorted, z the normal quantile of (1 - confidence)/2 and
    ``sigma^2 = (n (n-1) (2n+5) - ties_x - ties_y) / 18``, the interval is the slopes of ranks
    ``round((N + z sigma)/2)`` and ``round((N - z sigma)/2) + 1``. Same as
    ``scipy.stats.theilslopes(y, x, confidence)``. x, y (n,), n >= 2."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"x and y must both have shape (n,) with n >= 2, got {x.shape} and {y.shape}")
    dx = x[:, None] - x
    pos = dx > 0
    slopes = np.sort((y[:, None] - y)[pos] / dx[pos])
    nan = float("nan")
    if slopes.size == 0:
        return TheilSen(nan, nan, nan, nan)
    slope = float(np.median(slopes))
    intercept = float(np.median(y) - slope * np.median(x))
    alpha = 1.0 - confidence if confidence > 0.5 else confidence
    from scipy.special import ndtri  # loaded by the first trend fitted, not by every import

    z = ndtri(alpha / 2.0)
    n, nt = y.size, slopes.size
    sigma = np.sqrt((n * (n - 1) * (2 * n + 5) - _tie_term(x) - _tie_term(y)) / 18.0)
    if not np.isfinite(z * sigma):
        return TheilSen(slope, intercept, nan, nan)
    hi = min(int(np.round((nt - z * sigma) / 2.0)), nt - 1)
    lo = max(int(np.round((nt + z * sigma) / 2.0)) - 1, 0)
    if not (0 <= lo < nt and 0 <= hi < nt):
        return TheilSen(slope, intercept, nan, nan)
    return TheilSen(slope, intercept, float(slopes[lo]), float(slopes[hi]))


@dataclass(frozen=True)
class LeastSquaresSlope:
    """Least-squares line ``y = intercept + slope x``, correlation ``r`` and the two-sided p-value of
    the t-test of slope = 0 (n - 2 degrees of freedom)."""

    slope: float
    intercept: float
    r: float
    p_value: float


def least_squares_slope(x, y) -> LeastSquaresSlope:
    """Least-squares slope and its t-test: ``t = r sqrt((n - 2) / (1 - r^2))``,
    ``p = 2 P(T_{n-2} > |t|)``. Same as ``scipy.stats.linregress(x, y)`` (its formulas, including its
    1e-20 guard at |r| = 1). x, y (n,), n >= 2, x not all equal."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"x and y must both have shape (n,) with n >= 2, got {x.shape} and {y.shape}")
    if x.max() == x.min():
        raise ValueError("the least-squares slope needs at least two distinct x")
    n = x.size
    ssxm, ssxym, _, ssym = np.cov(x, y, bias=True).flat
    if ssxm == 0.0 or ssym == 0.0:
        r = float("nan") if ssxym == 0 else 0.0
    else:
        r = float(np.clip(ssxym / np.sqrt(ssxm * ssym), -1.0, 1.0))
    slope = float(ssxym / ssxm)
    intercept = float(y.mean() - slope * x.mean())
    if n == 2:
        p = 1.0 if y[0] == y[1] else 0.0
    else:
        df = n - 2
        tiny = 1.0e-20
        t = r * np.sqrt(df / ((1.0 - r + tiny) * (1.0 + r + tiny)))
        from scipy.special import stdtr

        p = float(2.0 * stdtr(df, -abs(t)))
    return LeastSquaresSlope(slope, intercept, r, p)


def t_quantile(q: float, df: int) -> float:
    """Quantile of Student's t with ``df`` degrees of freedom (``scipy.stats.t.ppf(q, df)``)."""
    from scipy.special import stdtrit

    return float(stdtrit(df, q))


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
    systematic_um: float = 0.0
    rate_systematic_um_per_shot: float = 0.0

    def predict_um(self, shots) -> np.ndarray:
        return self.intercept_um + self.rate_um_per_shot * np.asarray(shots, float)

    def prediction_band_um(self, shots) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper prediction bound (um) of a new inspection at ``shots`` (same confidence)."""
        x = np.asarray(self._x, float)
        n = x.size
        xs = np.asarray(shots, float)
        if n < 3 or not np.isfinite(self.rate_um_per_shot):
            nan = np.full(xs.shape, np.nan)
            return nan, nan
        t = t_quantile(0.5 * (1 + self.confidence), n - 2)
        sxx = float(((x - x.mean()) ** 2).sum())
        half = t * self.residual_sd_um * np.sqrt(1 + 1 / n + (xs - x.mean()) ** 2 / sxx)
        y = self.predict_um(xs)
        return y - half, y + half

    def forecast(self, threshold: float, below: bool | None = None) -> Forecast:
        """Shot count at which the trend reaches ``threshold`` (um), with its prediction interval,
        widened by the latest run's ``systematic_um`` (module docstring). ``below``: the threshold is
        reached by going down to it (True: a deposit level) or up to it (False: wear); a line moving
        the other way is then 'not approaching' even where it crosses (None: either way)."""
        base = self._forecast(threshold, below)
        b = float(self.systematic_um) if np.isfinite(self.systematic_um) else 0.0
        if not b > 0 or base.status != "ok":
            return base
        lows, highs = [base.shots_low], [base.shots_high]
        for f in (self._forecast(threshold - b, below), self._forecast(threshold + b, below)):
            if f.status == "ok":
                lows.append(f.shots_low)
                highs.append(f.shots_high)
            elif f.status == "already reached":
                lows.append(self.last_shot_count)
            else:
                highs.append(float("inf"))
        lo = [v for v in lows if not np.isnan(v)]
        return Forecast(threshold, base.shots, min(lo) if lo else float("nan"), max(highs), "ok")

    def _forecast(self, threshold: float, below: bool | None = None) -> Forecast:
        """:meth:`forecast` without the systematic widening."""
        nan = float("nan")
        if not self.significant:
            return Forecast(threshold, nan, nan, nan, f"no forecast: {self.status}")
        a, r = self.intercept_um, self.rate_um_per_shot
        if below is not None and (r >= 0 if below else r <= 0):
            last = self.predict_um(self.last_shot_count)
            if (last <= threshold) if below else (last >= threshold):
                return Forecast(threshold, nan, nan, nan, "already reached")
            return Forecast(threshold, nan, nan, nan, "not approaching the threshold")
        if r == 0 or (threshold - a) / r <= self.last_shot_count:
            last = self.predict_um(self.last_shot_count)
            if (r > 0 and last >= threshold) or (r < 0 and last <= threshold):
                return Forecast(threshold, nan, nan, nan, "already reached")
            return Forecast(threshold, nan, nan, nan, "not approaching the threshold")
        x = np.asarray(self._x, float)
        n = x.size
        xbar = x.mean()
        sxx = float(((x - xbar) ** 2).sum())
        t = t_quantile(0.5 * (1 + self.confidence), n - 2)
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


def systematic_rate_bound(x, b) -> float:
    """The most a per-run error of up to ``b`` (N,) um moves the least-squares slope against ``x``
    (N,): ``sum |x_i - xbar| b_i / Sxx`` (0 with fewer than two distinct x)."""
    x = np.asarray(x, float)
    b = np.abs(np.nan_to_num(np.asarray(b, float)))
    sxx = float(((x - x.mean()) ** 2).sum()) if x.size else 0.0
    return float((np.abs(x - x.mean()) * b).sum() / sxx) if sxx > 0 else 0.0


def _widen(tr: Trend, b: np.ndarray) -> Trend:
    """``tr`` with the systematic bounds ``b`` (its runs') applied (module docstring)."""
    if b is None or not np.any(np.nan_to_num(b) > 0):
        return tr
    from dataclasses import replace

    x = np.asarray(tr._x, float)
    extra = systematic_rate_bound(x, b) if np.unique(x).size >= 2 else 0.0
    return replace(tr, rate_low_um_per_shot=tr.rate_low_um_per_shot - extra,
                   rate_high_um_per_shot=tr.rate_high_um_per_shot + extra,
                   systematic_um=float(np.nan_to_num(b[-1])) if b.size else 0.0, rate_systematic_um_per_shot=extra)


def fit_trend(shots, values, config: TrendConfig = TrendConfig(), systematic_um=None) -> Trend:
    """Trend of ``values`` (N,) um against ``shots`` (N,) (one entry per run; repeats at one shot
    count are separate entries). Non-finite values are ignored. ``systematic_um`` (N,), optional:
    each run's systematic 95 % bound (module docstring; NaN taken as 0)."""
    x = np.asarray(shots, dtype=float)
    y = np.asarray(values, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"shots and values must both have shape (N,), got {x.shape} and {y.shape}")
    ok = np.isfinite(x) & np.isfinite(y)
    b = None
    if systematic_um is not None:
        b = np.asarray(systematic_um, float)
        if b.shape != x.shape:
            raise ValueError(f"systematic_um must have shape {x.shape}, got {b.shape}")
        b = b[ok]
    return _widen(_fit_trend(x[ok], y[ok], config), b)


def _fit_trend(x, y, config: TrendConfig) -> Trend:
    """:func:`fit_trend` of finite x, y, without systematic bounds."""
    n = int(x.size)
    nan = float("nan")
    first = float(x.min()) if n else nan
    last = float(x.max()) if n else nan
    if n < 2 or np.unique(x).size < 2:
        return Trend(nan, nan, nan, nan, nan, nan, n, first, last, config.confidence, False,
                     f"too little data: {n} run(s) at {np.unique(x).size} shot count(s); a rate needs 2 shot counts",
                     tuple(x), tuple(y))
    ts = theil_sen(x, y, config.confidence)
    rate, icpt = float(ts.slope), float(ts.intercept)
    resid = y - (icpt + rate * x)
    sd = float(np.sqrt((resid ** 2).sum() / (n - 2))) if n > 2 else nan
    if n < config.min_runs:
        return Trend(rate, float(ts.low_slope), float(ts.high_slope), icpt, sd, nan, n, first, last,
                     config.confidence, False,
                     f"too little data: {n} run(s); a forecast needs at least {config.min_runs}", tuple(x), tuple(y))
    p = least_squares_slope(x, y).p_value
    sig = bool(p < config.alpha)
    status = "ok" if sig else f"rate not significant (t-test p = {p:.3g} >= {config.alpha})"
    return Trend(rate, float(ts.low_slope), float(ts.high_slope), icpt, sd, p, n, first, last,
                 config.confidence, sig, status, tuple(x), tuple(y))
