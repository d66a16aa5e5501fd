"""The rules behind the plan and the report's plots, on known inputs: level forecasts and urgency
(analytics/plan.py), a forecast's direction (a deposit level is reached going down), hot spots as
areas (analytics/hotspots.py), what sets a trend plot's axis."""
import math

import numpy as np
import pytest

from analytics.hotspots import hot_spots
from analytics.limits import Levels
from analytics.plan import inspection_cadence_shots, next_inspection, plan_item, urgency_key
from analytics.wear import fit_trend

SHOTS = np.array([0, 300, 600, 900, 1200], float)


def test_forecasts_to_every_level_from_one_fit():
    y = 10 + 0.2 * SHOTS + np.array([3, -2, 1, -3, 2])  # 250 um at 1,200 shots
    tr = fit_trend(SHOTS, y)
    lv = Levels(200.0, 300.0, 400.0)
    item = plan_item("upper_rail", "p99_um", tr, lv, float(y[-1]), 1200, inspection_cadence_shots(SHOTS))
    assert (item.level, item.next_level) == ("watch", "warning")
    assert item.forecast("watch").status == "reached" and math.isnan(item.forecast("watch").shot_count)
    for name, thr in (("warning", 300.0), ("limit", 400.0)):
        f = item.forecast(name)
        assert f.shot_count == pytest.approx((thr - tr.intercept_um) / tr.rate_um_per_shot)
        assert f.low_shot_count < f.shot_count < f.high_shot_count
        same = tr.forecast(thr, below=False)
        assert (f.low_shot_count, f.high_shot_count) == pytest.approx((same.shots_low, same.shots_high))
    # ~1,450 shots to warning (low end ~1,410): sooner than the usual interval of 300 after 1,200
    low = item.forecast("warning").low_shot_count
    assert 1200 + 75 < low < 1500
    assert item.next_inspection_shot_count == 10 * math.floor(low / 10)
    # a higher level is more urgent than an earlier crossing of a lower one
    calm = plan_item("lower_rail", "p99_um", tr, Levels(260.0, 300.0, 400.0), float(y[-1]), 1200, 300.0)
    assert calm.level == "none" and urgency_key(item) < urgency_key(calm)


def test_next_inspection_rule():
    assert next_inspection(900, "limit", None, math.inf, 300) == (900, "limit reached: act before firing on")
    assert next_inspection(900, "none", "watch", math.inf, 300)[0] == 1200      # the usual interval
    assert next_inspection(900, "none", "watch", 1104.0, 300)[0] == 1100        # before the earliest crossing
    assert next_inspection(900, "watch", "warning", 910.0, 300)[0] == 970       # not sooner than a quarter interval
    assert math.isnan(next_inspection(0, "none", "watch", math.inf, float("nan"))[0])  # one inspection: no interval


def test_a_deposit_level_is_reached_going_down_only():
    y = -5000 + 3.0 * SHOTS  # a foreign body cleared away: rising from far below a -200 um level
    tr = fit_trend(SHOTS, y + np.array([1, -1, 2, -2, 0]))
    assert tr.forecast(-200.0).status == "ok"  # the line crosses -200 ...
    assert tr.forecast(-200.0, below=True).status == "already reached"  # ... but it is leaving the level
    falling = fit_trend(SHOTS, -0.1 * SHOTS + np.array([1, -1, 2, -2, 0]))
    assert falling.forecast(-200.0, below=True).shots == pytest.approx(falling.forecast(-200.0).shots)
    assert falling.forecast(200.0, below=False).status == "not approaching the threshold"


def test_hot_spots_are_areas_not_cells():
    z = np.arange(100) * 6.0
    s = np.arange(60) + 0.5
    region = np.repeat([0, 1], 30)
    rng = np.random.default_rng(1)
    rate = 0.10 + 0.005 * rng.standard_normal((100, 60))
    rate[:, 30:] = 0.01 + 0.002 * rng.standard_normal((100, 30))  # an insulator barely wearing
    rate[40:44, 10:13] += 0.2                                     # one spot of 12 cells on the rail
    rate[80, 45] += 0.5                                           # a single noisy cell: not an area
    spots = hot_spots(rate, z, s, region)
    assert len(spots) == 1
    (h,) = spots
    assert h.region_index == 0 and h.n_cells == 12
    assert (h.z_min_mm, h.z_max_mm, h.s_min_mm, h.s_max_mm) == (237.0, 261.0, 10.0, 13.0)
    assert h.peak_rate_um_per_shot == pytest.approx(rate[40:44, 10:13].max())


def test_trend_axes_leave_events_at_the_edge():
    from pipelines.report.trends import levels_shown, robust_range

    lv = Levels(-100.0, -200.0, -300.0)
    y = np.array([-5011.0, -5010.0, -5009.0, -90.0, -102.0])  # a foreign body in three inspections
    assert robust_range(y, lv).tolist() == [False, False, False, True, True]
    assert levels_shown(lv, "watch") == [("watch", -100.0), ("warning", -200.0)]  # reached, and the next
    assert [n for n, _ in levels_shown(lv, "none")] == ["watch"]
