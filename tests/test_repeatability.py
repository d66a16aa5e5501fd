"""ICC(2,1) against published and reference figures."""
import numpy as np
import pytest

from analytics.errors import DegenerateFitError
from analytics.repeatability import icc

# Shrout & Fleiss (1979), Table 2: 6 targets rated by 4 judges; their Table 4 gives ICC(2,1) = 0.29
SHROUT_FLEISS = np.array([[9, 2, 5, 8], [6, 1, 3, 2], [8, 4, 6, 8], [7, 1, 2, 6], [10, 5, 6, 9], [6, 2, 4, 7]], float)


def test_shrout_fleiss_table_4_and_pingouins_interval():
    res = icc(SHROUT_FLEISS)
    assert round(res.icc, 2) == 0.29 and (res.n_targets, res.n_raters) == (6, 4)
    # pingouin 0.7.0 intraclass_corr (ICC2 row, CI95 unrounded) on the same table
    assert res.icc == pytest.approx(0.28976377952755916, abs=1e-12)
    assert (res.ci_low, res.ci_high) == pytest.approx((0.018786513374712058, 0.7610843696489527), abs=1e-12)


def test_repeats_that_agree_have_icc_near_one_and_noise_lowers_it():
    rng = np.random.default_rng(3)
    truth = rng.normal(0, 10, (200, 1))
    tight = icc(truth + rng.normal(0, 0.5, (200, 3)))
    loose = icc(truth + rng.normal(0, 10, (200, 3)))
    assert tight.icc > 0.99 and tight.ci_low < tight.icc < tight.ci_high
    assert 0.35 < loose.icc < 0.65  # true ICC = 100 / (100 + 100) = 0.5
    assert loose.ci_low < 0.5 < loose.ci_high


def test_nan_rows_dropped_and_too_few_targets_refused():
    v = np.vstack([SHROUT_FLEISS, [[np.nan, 1, 2, 3]]])
    assert icc(v).n_targets == 6
    with pytest.raises(DegenerateFitError, match="at least 2 repeats and 5 common targets"):
        icc(SHROUT_FLEISS[:4])
    with pytest.raises(ValueError, match=r"shape \(T, R\)"):
        icc(np.zeros(5))
