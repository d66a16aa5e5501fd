"""Repeatability of inspections: intraclass correlation between repeated runs at one shot count.

The runs are put on the common z grid (:mod:`analytics.zgrid`) so that the same target (a z node
for straightness, a (z, s) cell for deviation) is compared across repeats. The ICC is
``ICC(2,1)`` of Shrout and Fleiss (1979; two-way random effects, absolute agreement, single
measurement; McGraw and Wong's ``ICC(A,1)``), from the two-way ANOVA mean squares of the
T targets x R repeats table::

    ICC = (MS_T - MS_E) / (MS_T + (R - 1) MS_E + R (MS_R - MS_E) / T)

with its 95 % confidence interval from the F distribution (McGraw and Wong 1996, case 2A; the
Satterthwaite degrees of freedom ``v``), the formulas ``pingouin.intraclass_corr`` uses. The tests
reproduce Shrout and Fleiss's Table 4 (0.29 on their 6 x 4 example) and pingouin's interval.
Targets missing in any repeat are left out.
"""
from __future__ import annotations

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


def icc(values, confidence: float = 0.95) -> ICCResult:
    """ICC(2,1) of ``values`` (T targets, R repeats) with its ``confidence`` interval; rows with a NaN
    are dropped. Needs at least 2 repeats and 5 common targets."""
    v = np.asarray(values, float)
    if v.ndim != 2:
        raise ValueError(f"expected values of shape (T, R), got {v.shape}")
    if not 0 < confidence < 1:
        raise ValueError(f"expected a confidence in (0, 1), got {confidence}")
    v = v[np.all(np.isfinite(v), axis=1)]
    n, k = v.shape
    if k < 2 or n < 5:
        raise DegenerateFitError(f"ICC needs at least 2 repeats and 5 common targets, got {k} and {n}")
    grand = v.mean()
    ss_targets = k * np.sum((v.mean(axis=1) - grand) ** 2)
    ss_raters = n * np.sum((v.mean(axis=0) - grand) ** 2)
    ss_error = np.sum((v - grand) ** 2) - ss_targets - ss_raters
    df_t, df_e = n - 1, (n - 1) * (k - 1)
    ms_t, ms_r, ms_e = ss_targets / df_t, ss_raters / (k - 1), ss_error / df_e
    denom = ms_t + (k - 1) * ms_e + k * (ms_r - ms_e) / n
    if not denom > 0:
        raise DegenerateFitError("ICC undefined: the repeats do not vary (all mean squares are zero)")
    r = (ms_t - ms_e) / denom
    # confidence interval (McGraw & Wong 1996, case 2A): Satterthwaite df of the denominator
    fj = ms_r / ms_e if ms_e > 0 else np.inf
    a = n * (1 + (k - 1) * r) - k * r
    vdf = df_e * (k * r * fj + a) ** 2 / (df_t * k ** 2 * r ** 2 * fj ** 2 + a ** 2)
    q = 1 - (1 - confidence) / 2
    from scipy.special import fdtri  # loaded when an ICC is computed, not by every import

    f_u, f_l = fdtri(df_t, vdf, q), fdtri(vdf, df_t, q)
    c = k * ms_r + (k * n - k - n) * ms_e
    low = n * (ms_t - f_u * ms_e) / (f_u * c + n * ms_t)
    high = n * (f_l * ms_t - ms_e) / (c + n * f_l * ms_t)
    return ICCResult(float(r), float(low), float(high), n, k)
