"""The wear trend's statistics (NumPy over scipy.special) agree with scipy.stats, which the ingest
path no longer imports."""
import numpy as np
import pytest
from scipy import stats

from analytics.wear import least_squares_slope, t_quantile, theil_sen

REL = 1e-10


def _close(a, b):
    return np.isclose(a, b, rtol=REL, atol=0.0) or (np.isnan(a) and np.isnan(b))


def _cases():
    rng = np.random.default_rng(2024)
    for n in (2, 3, 4, 5, 7, 12, 30, 61):
        x = np.sort(rng.choice(np.arange(0, 2000, 100), size=n)).astype(float)  # repeats at one shot count
        if np.unique(x).size < 2:
            x[-1] += 100.0
        y = 0.05 * x + rng.normal(0, 5, n)
        yield x, y
        yield rng.uniform(0, 1e4, n), rng.normal(0, 1, n)  # no ties, no trend
        yield x, np.round(y)  # ties in y too


@pytest.mark.parametrize("confidence", [0.5, 0.8, 0.9, 0.95, 0.99])
def test_theil_sen_matches_scipy(confidence):
    for x, y in _cases():
        ours = theil_sen(x, y, confidence)
        ref = stats.theilslopes(y, x, alpha=confidence)
        for a, b in ((ours.slope, ref.slope), (ours.intercept, ref.intercept),
                     (ours.low_slope, ref.low_slope), (ours.high_slope, ref.high_slope)):
            assert _close(a, b), (len(x), confidence, a, b)


def test_least_squares_slope_matches_linregress():
    for x, y in _cases():
        ours = least_squares_slope(x, y)
        ref = stats.linregress(x, y)
        for a, b in ((ours.slope, ref.slope), (ours.intercept, ref.intercept), (ours.r, ref.rvalue),
                     (ours.p_value, ref.pvalue)):
            assert _close(a, b), (len(x), a, b)
    perfect = least_squares_slope([0.0, 1.0, 2.0, 3.0], [1.0, 3.0, 5.0, 7.0])
    assert _close(perfect.p_value, stats.linregress([0, 1, 2, 3], [1, 3, 5, 7]).pvalue)
    with pytest.raises(ValueError, match="distinct x"):
        least_squares_slope([1.0, 1.0, 1.0], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match=r"shape \(n,\)"):
        theil_sen([1.0], [2.0])


def test_t_quantile_matches_scipy():
    for df in (1, 2, 3, 5, 10, 30, 100):
        for q in (0.5, 0.75, 0.9, 0.95, 0.975, 0.995):
            assert _close(t_quantile(q, df), stats.t.ppf(q, df))
