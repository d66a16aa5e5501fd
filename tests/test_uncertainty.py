"""The 95 % uncertainty of cells, region means, straightness, trends and findings
(analytics/uncertainty.py, issue 18 item 5), on inputs whose errors are known: simulated frames of the
design contour with a known wear field and point noise, registered at the true pose plus an injected
error of stated 95 % uncertainty (random per frame, and a systematic vertical offset shared by all)."""
from __future__ import annotations

import numpy as np
import pytest

from analytics.deviation import DeviationConfig, deviation_grid_reference, region_summary
from analytics.frames import pad_frames
from analytics.registration_types import RegistrationResult
from analytics.straightness import StraightnessConfig, straightness
from analytics.uncertainty import (K95, PoseUncertainty, region_mean_u95, second_difference_sigma, straightness_u95,
                                   with_uncertainty)
from analytics.wear import fit_trend
from pipelines.checks import CheckThresholds, check_pose_determined

F, M, NOISE_UM = 120, 1500, 8.0
U95 = {"tx": 6.0, "ty": 15.0, "split": 10.0, "roll": 0.2e-3}
KAPPA = 0.7  # the systematic offset: this fraction of the split bound, the same in every frame


def wear_um(s_mm, perimeter_mm):
    return 20.0 + 10.0 * np.sin(2 * np.pi * np.asarray(s_mm) / perimeter_mm)


def _reg(roll, tx_mm, ty_mm, u95=None):
    f = roll.size
    z = np.zeros(f)
    extra = {} if u95 is None else {"tx_u95_um": np.full(f, u95["tx"]), "ty_u95_um": np.full(f, u95["ty"]),
                                    "roll_u95_rad": np.full(f, u95["roll"]),
                                    "ty_split_bound_um": np.full(f, u95["split"])}
    return RegistrationResult(roll, tx_mm, ty_mm, z, z.astype(np.int64), np.ones(f, bool), z, z, z, np.ones(f, bool),
                              np.array(["ok"] * f), **extra)


def make_scene(profile, seed: int = 18, inject: bool = True):
    """Frames of a worn bore seen at known poses, and the registration with an injected pose error
    (none: ``inject`` False); the grid, the registration and each cell's true deviation."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(0, profile.perimeter_mm, (F, M))
    q, n = profile.point_at(s.ravel())
    d_um = wear_um(s.ravel(), profile.perimeter_mm) + rng.normal(0, NOISE_UM, s.size)
    q = q + n * d_um[:, None] * 1e-3
    roll_t = rng.uniform(-0.05, 0.05, F)
    t_t = rng.uniform(-0.5, 0.5, (F, 2))
    fr = np.repeat(np.arange(F), M)
    c, sn = np.cos(-roll_t[fr]), np.sin(-roll_t[fr])
    p = q - t_t[fr]
    xy = np.stack([c * p[:, 0] - sn * p[:, 1], sn * p[:, 0] + c * p[:, 1]], axis=1)
    frames = pad_frames(fr, xy, F)
    rand_ty = np.sqrt(U95["ty"] ** 2 - U95["split"] ** 2)
    e_tx = rng.normal(0, U95["tx"] / K95, F)
    e_ty = rng.normal(0, rand_ty / K95, F) + KAPPA * U95["split"]
    e_roll = rng.normal(0, U95["roll"] / K95, F)
    k = 1.0 if inject else 0.0
    reg = _reg(roll_t + k * e_roll, t_t[:, 0] + k * 1e-3 * e_tx, t_t[:, 1] + k * 1e-3 * e_ty, U95)
    grid = deviation_grid_reference(frames, reg, profile, DeviationConfig(engine="numpy"))
    truth = wear_um(grid.s_mm, profile.perimeter_mm)
    return grid, reg, truth


@pytest.fixture(scope="module")
def scene(profile):
    return make_scene(profile)


def test_cell_u95_covers_the_true_error(scene):
    grid, reg, truth = scene
    g = with_uncertainty(grid, reg)
    err = np.abs(g.deviation_um - truth)
    covered = float(np.mean(err <= g.u95_um))
    assert 0.90 <= covered <= 0.995, covered  # stated 95 %; not a blanket bound either
    # the pose part matters: the same cells stated with the point noise alone are not covered
    known = _reg(reg.roll_rad, reg.tx_mm, reg.ty_mm, {"tx": 0.0, "ty": 0.0, "split": 0.0, "roll": 0.0})
    g0 = with_uncertainty(grid, known)
    assert float(np.mean(err <= g0.u95_um)) < 0.80
    # without a stated pose uncertainty nothing is stated
    assert np.isnan(with_uncertainty(grid, _reg(reg.roll_rad, reg.tx_mm, reg.ty_mm)).u95_um).all()


def test_region_mean_u95_keeps_the_systematic_part(scene):
    grid, reg, truth = scene
    g = with_uncertainty(grid, reg)
    summ = region_summary(g)
    cu = g.uncertainty
    for i, name in enumerate(summ.region):
        sel = g.usable & (g.region == grid.bins.regions.index(name))
        if "rail" in name:  # the vertical offset moves a rail's cells together: its bound stays whole
            assert abs(summ.mean_um[i] - truth[sel].mean()) <= summ.mean_u95_um[i], name
            assert summ.systematic_u95_um[i] > 0.9 * U95["split"]
            assert summ.mean_u95_um[i] >= summ.systematic_u95_um[i]
            # ... and does not average down: a tenth of the frames gives the same systematic part
            few = sel & (cu.frame_pos < F // 10)
            u_few, sys_few = region_mean_u95(cu, few)
            assert sys_few == pytest.approx(summ.systematic_u95_um[i], rel=0.05)
            assert u_few > summ.mean_u95_um[i]  # while the random part does
        else:  # an insulator's normal is horizontal: no systematic part, the random part averages down
            assert summ.systematic_u95_um[i] < 0.05 * U95["split"]
            few = sel & (cu.frame_pos < F // 10)
            assert region_mean_u95(cu, few)[0] > 2.5 * summ.mean_u95_um[i]  # ~sqrt(10)


def test_region_mean_u95_coverage(scene):
    """Over many draws of the pose errors (same cells, the linear model of each cell's error), the
    region means' true error lies within the stated u95 in >= 90 % of draws, and the random parts
    alone (the systematic left out) would not cover the rails'."""
    grid, reg, _ = scene
    g = with_uncertainty(grid, reg)
    cu = g.uncertainty
    rng = np.random.default_rng(3)
    pose = PoseUncertainty.from_registration(reg)
    sens = cu.pose_um / np.stack([pose.tx_um, pose.ty_um, pose.roll_rad], axis=1)[cu.frame_pos]
    regions = [(name, g.usable & (g.region == i)) for i, name in enumerate(grid.bins.regions)]
    stated = {name: region_mean_u95(cu, sel) for name, sel in regions}
    hits = {name: 0 for name, _ in regions}
    random_only = {name: 0 for name, _ in regions}
    trials = 300
    for _ in range(trials):
        e = rng.normal(0, 1, (F, 3)) * np.stack([pose.tx_um, pose.ty_um, pose.roll_rad], axis=1)
        kappa = rng.uniform(-1, 1)
        err = (rng.normal(0, 1, cu.noise_um.size) * cu.noise_um + (sens * e[cu.frame_pos]).sum(1)
               + kappa * sens[:, 1] * pose.split_u95_um[cu.frame_pos])
        for name, sel in regions:
            u, sys = stated[name]
            m = abs(err[sel].mean())
            hits[name] += m <= u
            random_only[name] += m <= np.sqrt(max(u ** 2 - sys ** 2, 0.0))
    assert all(h / trials >= 0.90 for h in hits.values()), hits
    assert random_only["upper_rail"] / trials < 0.5 and random_only["lower_rail"] / trials < 0.5, random_only


def test_straightness_u95(profile):
    rng = np.random.default_rng(5)
    f = 400
    z = np.linspace(0, 2000, f)
    spot = np.tile([[0.3, -0.2]], (f, 1))
    roll, t = np.zeros(f), np.zeros((f, 2))
    trials = 300
    const = PoseUncertainty.from_u95(np.full(f, 6.0), np.full(f, 15.0), np.full(f, 0.2e-3), np.full(f, 10.0))
    side_u, arch_u = straightness_u95(z, spot, roll, t, const)
    hits = np.zeros(2)
    for _ in range(trials):
        e_tx = rng.normal(0, const.tx_um)
        e_ty = rng.normal(0, const.ty_um) + rng.uniform(-1, 1) * 10.0  # a shared offset: cancels in the chord
        e_roll = rng.normal(0, const.roll_rad, f)
        st = straightness(z, spot, roll + e_roll, t + 1e-3 * np.stack([e_tx, e_ty], 1))
        inside = [np.abs(st.side_um[1:-1]) <= side_u[1:-1], np.abs(st.arch_um[1:-1]) <= arch_u[1:-1]]
        hits += [np.mean(v) for v in inside]
    assert np.all(hits / trials >= 0.90), hits / trials
    # a shared offset cancels in the chord; one that grows along z as a bow does not
    bow = 10.0 * (1 - ((z - 1000) / 1000) ** 2)
    grown = PoseUncertainty.from_u95(np.zeros(f), bow, np.zeros(f), bow)  # all of ty systematic
    assert straightness_u95(z, spot, roll, t, PoseUncertainty.from_u95(
        np.zeros(f), np.full(f, 10.0), np.zeros(f), np.full(f, 10.0)))[1][1:-1] == pytest.approx(0.0, abs=1e-9)
    assert straightness_u95(z, spot, roll, t, grown)[1][f // 2] == pytest.approx(10.0, rel=0.01)
    assert np.isnan(straightness_u95(z, spot, roll, t, None)[0]).all()


def test_trend_interval_widened_by_the_systematic_bound():
    shots = np.array([0, 300, 600, 900, 1200, 1500], float)
    values = 10 + 0.05 * shots + np.array([1.0, -1.5, 0.5, 2.0, -1.0, 0.3])
    plain = fit_trend(shots, values)
    b = np.full(shots.size, 8.0)
    wide = fit_trend(shots, values, systematic_um=b)
    extra = (np.abs(shots - shots.mean()) * 8.0).sum() / ((shots - shots.mean()) ** 2).sum()
    assert wide.rate_systematic_um_per_shot == pytest.approx(extra)
    assert wide.rate_low_um_per_shot == pytest.approx(plain.rate_low_um_per_shot - extra)
    assert wide.rate_high_um_per_shot == pytest.approx(plain.rate_high_um_per_shot + extra)
    assert wide.rate_um_per_shot == plain.rate_um_per_shot
    f0, f1 = plain.forecast(150.0, below=False), wide.forecast(150.0, below=False)
    assert f1.shots == f0.shots and f1.status == "ok"
    assert f1.shots_low < f0.shots_low and f1.shots_high > f0.shots_high
    # the widened interval holds the crossings of the threshold -+ the bound
    assert f1.shots_low <= plain.forecast(150.0 - 8.0, below=False).shots_low
    assert f1.shots_high >= plain.forecast(150.0 + 8.0, below=False).shots_high
    # zeros: as without
    same = fit_trend(shots, values, systematic_um=np.zeros(shots.size))
    assert same.forecast(150.0, below=False) == f0 and same.rate_low_um_per_shot == plain.rate_low_um_per_shot


def test_pose_determined_warns_and_passes():
    f = 100
    t = CheckThresholds()
    z = np.zeros(f)
    good = _reg(z, z, z, {"tx": 5.0, "ty": 12.0, "split": 8.0, "roll": 0.1e-3})
    assert check_pose_determined(good, t).verdict == "pass"
    assert check_pose_determined(_reg(z, z, z), t).verdict == "pass"  # none stated: passes, says so
    assert "states no pose uncertainty" in check_pose_determined(_reg(z, z, z), t).description
    ty_bad = _reg(z, z, z, {"tx": 5.0, "ty": 12.0, "split": 8.0, "roll": 0.1e-3})
    ty_bad.ty_u95_um[:10] = 30.0  # 10 % of frames poorly determined: p95 beyond 20 um
    r = check_pose_determined(ty_bad, t)
    assert r.verdict == "warn" and not r.blocking and "vertical offset" in r.description
    roll_bad = _reg(z, z, z, {"tx": 5.0, "ty": 12.0, "split": 8.0, "roll": 0.3e-3})
    r = check_pose_determined(roll_bad, t)
    assert r.verdict == "warn" and "roll" in r.description and "vertical" not in r.description
    few = _reg(z, z, z, {"tx": 5.0, "ty": 12.0, "split": 8.0, "roll": 0.1e-3})
    few.ty_u95_um[:3] = 30.0  # 3 % only: p95 within
    assert check_pose_determined(few, t).verdict == "pass"


def test_report_shows_the_interval_and_significance():
    from pipelines.report.sections import findings_table, plan_section

    row = {"urgency": 1, "region": "upper_rail", "metric": "p99_um", "value_um": 196.0, "value_u95_um": 9.0,
           "level": "warning", "next_level": "limit", "shot_count": 1500,
           "watch_um": 100.0, "watch_shot_count": np.nan, "watch_low_shot_count": np.nan,
           "watch_high_shot_count": np.nan, "warning_um": 150.0, "warning_shot_count": np.nan,
           "warning_low_shot_count": np.nan, "warning_high_shot_count": np.nan, "limit_um": 200.0,
           "limit_shot_count": 1560.0, "limit_low_shot_count": 1510.0, "limit_high_shot_count": 1700.0,
           "next_level_shot_count": 1560.0, "next_inspection_shot_count": 1510.0,
           "next_inspection_rule": "the lower end of the limit's interval", "forecast_status": "ok"}
    html = plan_section([row], "L01")
    assert "limit reached between 1,510 and 1,700 shots" in html
    assert "196.0 &plusmn; 9.0" in html and "may already be at limit" in html
    assert "may still be below" not in html
    base = {"kind": "wear", "region": "upper_rail", "z_min_mm": 0.0, "z_max_mm": 10.0, "s_min_mm": 0.0,
            "s_max_mm": 2.0, "depth_um": 60.0, "area_mm2": 12.0, "volume_mm3": 0.1, "z_mm": None}
    out = findings_table([dict(base, depth_u95_um=70.0, significant=False),
                          dict(base, depth_u95_um=20.0, significant=True), dict(base)], {})
    assert out.count("not significant") == 1 and "± 70: not significant" in out and "± 20<" in out


def test_second_difference_sigma_reads_the_spot_noise_under_a_bow():
    """The spot's scatter from second differences is unbiased for normal noise on a bowed centre line
    (the running-median MAD it replaced read 2.5 um for 3 um on this input) and ignores a glint."""
    z = 1000.0 + 5.0 * np.arange(300) + np.random.default_rng(0).uniform(-0.5, 0.5, 300)
    bow_um = 300.0 * np.sin(np.pi * (z - z[0]) / (z[-1] - z[0]))
    est = []
    for seed in range(60):
        v = bow_um + np.random.default_rng(seed).normal(0, 3.0, z.size)
        v[[40, 41]] += 500.0  # a glint
        v[100] = np.nan  # a lost spot
        est.append(second_difference_sigma(z, v))
    assert np.mean(est) == pytest.approx(3.0, rel=0.03)
    assert second_difference_sigma(z[:2], bow_um[:2]) == 0.0


def _eq8_matrix(z, end_frames):
    """Eq. 8a is linear in the spot coordinate: its (F, F) matrix, column j the response to frame j."""
    from analytics.straightness import eq8_um

    return np.stack([eq8_um(z, np.eye(z.size)[j] * 1e-3, end_frames) for j in range(z.size)], 1)


@pytest.mark.parametrize("f, k", [(40, 11), (15, 11), (6, 11), (40, 1)])
def test_straightness_u95_is_the_chords_variance(f, k):
    """The u95 of eq. 8a equals K95 sqrt(sum_j C_nj^2 u_j^2) with C eq. 8a's own matrix (found by
    feeding it unit vectors), whatever the run's length: the ends' frames overlapping on a short run,
    or eq. 8 itself (k = 1)."""
    rng = np.random.default_rng(f)
    z = np.sort(rng.uniform(0, 3000, f))
    spot = np.tile([[0.0, 0.0]], (f, 1))
    u_y = rng.uniform(1.0, 6.0, f)
    pose = PoseUncertainty.from_u95(np.zeros(f), K95 * u_y, np.zeros(f), np.zeros(f))
    _, arch_u = straightness_u95(z, spot, np.zeros(f), np.zeros((f, 2)), pose, k)
    c = _eq8_matrix(z, k)
    assert arch_u == pytest.approx(K95 * np.sqrt((c ** 2) @ (u_y ** 2)), rel=1e-9)


def test_straightness_chord_ends_keep_coverage_within_a_run():
    """Eq. 8 reads the chord off one frame at each end, so those two spots' noise shifts a whole
    run's figures at once: its frames' coverage swings from run to run even with the right sigma.
    Eq. 8a (11 frames at each end) keeps the mean coverage at 95 % and halves the runs whose frames
    are covered less than 90 %. Pure spot noise (3 um) on a bowed bore, 300 frames, 200 runs."""
    from analytics.straightness import eq8_um

    f = 300
    z = 1000.0 + 5.0 * np.arange(f)
    bow = 0.3 * np.sin(np.pi * (z - z[0]) / (z[-1] - z[0]))
    truth = eq8_um(z, -bow)
    pose = PoseUncertainty(np.zeros(f), np.zeros(f), np.zeros(f), np.zeros(f))
    low, mean_cov, rms = {}, {}, {}
    for k in (1, 11):
        cov, r = [], []
        for seed in range(200):
            spot = np.c_[np.zeros(f), -bow] + np.random.default_rng(seed).normal(0, 3e-3, (f, 2))
            st = straightness(z, spot, np.zeros(f), np.zeros((f, 2)), pose, StraightnessConfig(end_frames=k))
            cov.append(np.mean(np.abs(st.arch_um - truth) <= st.arch_u95_um))
            r.append(np.sqrt(np.mean((st.arch_um - truth) ** 2)))
        low[k], mean_cov[k], rms[k] = np.mean(np.array(cov) < 0.9), np.mean(cov), np.mean(r)
    assert 0.93 <= mean_cov[11] <= 0.97 and 0.93 <= mean_cov[1] <= 0.97, mean_cov
    assert low[11] <= 0.07 and low[11] <= 0.6 * low[1], low
    assert rms[11] < 0.92 * rms[1], rms


def test_straightness_config_is_checked():
    from analytics.errors import ConfigError
    from pipelines.config import PipelineConfig

    assert PipelineConfig.from_dict({"straightness": {"end_frames": 5}}).straightness.end_frames == 5
    with pytest.raises(ConfigError, match="end_frames"):
        PipelineConfig.from_dict({"straightness": {"end_frames": 0}})
    with pytest.raises(ConfigError):
        PipelineConfig.from_dict({"straightness": {"ends": 5}})
