"""Repeatability of inspections: intraclass correlation between repeated runs at one shot count.

The runs are put on the common z grid (:mod:`analytics.zgrid`) so that the same target (a z node
for straightness, a (z, s) cell for deviation) is compared across repeats. The ICC is
``ICC(2,1)`` of Shrout and Fleiss (two-way random effects, absolute agreement, single measurement,
McGraw and Wong's ``ICC(A,1)``) with its 95 % F-test confidence interval, computed by
``pingouin.intraclass_corr`` (with its default rounding of the
interval to two decimals switched off). Targets missing in any repeat are left out.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .errors import DegenerateFitError

__all__ = ["ICCResult", "icc"]


@dataclass(frozen=True)
class ICCResult:
    """``icc`` with its 95 % interval ``ci_low``/``ci_high``, over ``n_targets`` targets and ``n_raters`` repeats."""

    icc: float
    ci_low: float
    ci_high: float
    n_targets: int
    n_raters: int
    icc_type: str = "ICC2 (two-way random, absolute agreement, single)"


def icc(values) -> ICCResult:
    """ICC(2,1) of ``values`` (T targets, R repeats); rows with a NaN are dropped."""
    # deferred: pingouin (with pandas, scipy.stats) takes ~3.8 s to import; only `bore repeatability` needs it
    import pandas as pd
    import pingouin as pg

    v = np.asarray(values, float)
    if v.ndim != 2:
        raise ValueError(f"expected values of shape (T, R), got {v.shape}")
    v = v[np.all(np.isfinite(v), axis=1)]
    t, r = v.shape
    if r < 2 or t < 5:
        raise DegenerateFitError(f"ICC needs at least 2 repeats and 5 common targets, got {r} and {t}")
    df = pd.DataFrame({"target": np.repeat(np.arange(t), r), "rater": np.tile(np.arange(r), t),
                       "value": v.ravel()})
    saved = dict(pg.options)
    pg.options.pop("round.column.CI95", None)  # pingouin rounds the interval to 2 decimals by default
    try:
        with warnings.catch_warnings():  # pingouin's own use of a pandas keyword pandas deprecates
            warnings.filterwarnings("ignore", message="The inplace keyword")
            res = pg.intraclass_corr(data=df, targets="target", raters="rater", ratings="value")
    finally:
        pg.options.clear()
        pg.options.update(saved)
    res = res.set_index("Type")
    row = res.loc["ICC(A,1)" if "ICC(A,1)" in res.index else "ICC2"]  # pingouin >= 0.6 / older names
    ci = row["CI95"] if "CI95" in row else row["CI95%"]
    return ICCResult(float(row["ICC"]), float(ci[0]), float(ci[1]), t, r)
