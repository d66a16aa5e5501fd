"""Issue 12: registration quality that measures misregistration and noise, not wear; bins per
segment; cells robust to glints (against the simulator's truth)."""
import dataclasses

import numpy as np
import pytest

from analytics.bins import ContourBins
from analytics.deviation import DeviationConfig, deviation_grid
from analytics.metrics import pose_errors
from analytics.profile import BoreProfile
from analytics.quality import registration_quality
from analytics.registration import register_frames
from pipelines.bench.targets import ACCEPTANCE
from pipelines.checks import CheckThresholds, check_deviation_grid
from sensors.profiles import rail_insulator_profile
from sensors.simulator import LauncherModel, ScanConfig, simulate_run

SCAN = ScanConfig(n_frames=200, outlier_fraction=0.01)   # 1 % glints
SHOTS = (0, 1500, 3000)


@pytest.fixture(scope="module")
def worn_runs(profile):
    model = LauncherModel.build("Q01", profile, seed=3, bore_length_mm=2000.0)
    out = {}
    for sh in SHOTS:
        sim = simulate_run(model, sh, np.random.default_rng([12, sh]), SCAN)
        frames = sim.padded()
        reg = register_frames(frames, profile)
        out[sh] = (sim, frames, reg, deviation_grid(frames, reg, profile))
    return out


def verdicts(results):
    return {r.name: r for r in results}


@pytest.mark.parametrize("shots", SHOTS)
def test_a_worn_bore_passes_the_quality_checks(worn_runs, shots):
    sim, _, reg, grid = worn_runs[shots]
    res = verdicts(check_deviation_grid(grid, CheckThresholds()))
    assert all(r.verdict == "pass" for r in res.values()), {n: r.description for n, r in res.items()}
    q = registration_quality(grid)
    assert np.nanpercentile(q.pose_jump_um, 99) < CheckThresholds().max_pose_jump_um / 1.5
    assert 5.0 < np.nanmedian(q.noise_um) < 12.0           # the 10 um point noise, not the wear
    # the old figure grows with wear: it is no check any more
    if shots == 3000:
        assert np.nanmedian(reg.rms_um) > 30.0


def test_pose_error_of_a_new_bore(worn_runs):
    sim, _, reg, _ = worn_runs[0]
    t = sim.truth
    pose = pose_errors(reg.roll_rad, reg.tx_mm, reg.ty_mm, t.roll_rad, t.tx_mm, t.ty_mm)[2]
    assert np.percentile(pose, 99) <= ACCEPTANCE.pose_p99_um


def test_perturbed_frames_are_flagged_by_name(worn_runs, profile):
    sim, frames, reg, _ = worn_runs[3000]
    rng = np.random.default_rng(5)
    bad = np.sort(rng.choice(reg.n_frames, reg.n_frames // 10, replace=False))   # a tenth of the frames
    ang = rng.uniform(0, 2 * np.pi, bad.size)
    tx, ty, roll = reg.tx_mm.copy(), reg.ty_mm.copy(), reg.roll_rad.copy()
    tx[bad] += 0.05 * np.cos(ang)     # 50 um
    ty[bad] += 0.05 * np.sin(ang)
    roll[bad] += 1e-3 * rng.choice([-1.0, 1.0], bad.size)   # 1 mrad
    perturbed = dataclasses.replace(reg, tx_mm=tx, ty_mm=ty, roll_rad=roll)
    grid = deviation_grid(frames, perturbed, profile)
    numbers = np.arange(reg.n_frames) + 1000   # frame numbers as the run names them
    res = verdicts(check_deviation_grid(grid, CheckThresholds(), numbers))
    assert res["pose_consistency"].verdict == "warn"
    assert res["registration_consistent"].verdict == "pass"   # 10 % is not a failed run
    flagged = registration_quality(grid).inconsistent(CheckThresholds().max_pose_jump_um)
    assert set(flagged) == set(bad)
    assert str(numbers[bad[0]]) in res["pose_consistency"].description
    assert res["pose_consistency"].metadata["inconsistent_frames"] == bad.size


@pytest.mark.parametrize("width_mm", [48.0, 52.0])
def test_a_run_registered_against_the_wrong_profile_is_refused(worn_runs, width_mm):
    _, frames, _, _ = worn_runs[1500]
    wrong = BoreProfile.from_dict(rail_insulator_profile(f"w{width_mm:g}", width_mm=width_mm))
    reg = register_frames(frames, wrong)
    res = verdicts(check_deviation_grid(deviation_grid(frames, reg, wrong), CheckThresholds()))
    assert res["registration_consistent"].verdict == "fail" and "frame(s)" in res["registration_consistent"].description
    assert res["pose_consistency"].verdict == "warn"


def test_bins_never_span_a_junction(profile):
    bins = ContourBins.for_profile(profile, 1.0)
    for sg_i, sg in enumerate(profile.segments):
        mine = bins.segment == sg_i
        assert bins.lo_mm[mine].min() == pytest.approx(sg.s0_mm) and bins.hi_mm[mine].max() == pytest.approx(sg.s1_mm)
    assert (bins.lo_mm[1:] == bins.hi_mm[:-1]).all()
    assert 0.5 <= bins.width_mm.min() and bins.width_mm.max() < 1.5
    assert (profile.segment_at(bins.lo_mm + 1e-9) == bins.segment).all()
    assert (profile.segment_at(bins.hi_mm - 1e-9) == bins.segment).all()


def test_glints_do_not_move_cells_and_junction_bins_are_accurate(worn_runs):
    sim, _, _, grid = worn_runs[1500]
    truth = sim.truth_grid_um(grid.bins.centres_mm, grid.bins.width_mm)
    dense = grid.dense(where=grid.trusted)
    err = np.abs(dense - truth)
    ok = np.isfinite(err)
    assert np.percentile(err[ok], 99) <= ACCEPTANCE.grid_p99_um
    assert np.percentile(err[:, grid.bins.at_junction][ok[:, grid.bins.at_junction]], 99) <= ACCEPTANCE.grid_p99_um
    # every simulated glint (0.3-4 mm off the surface) was dropped: ~1 % of the points
    pts = sim.padded().counts.sum()
    assert 0.008 * pts < grid.n_glints.sum() < 0.012 * pts
    assert err[ok].max() < 60.0      # no cell is made by glints (the old grid had -815 um cells)
    assert grid.trusted.mean() > 0.99 and np.median(grid.spread_um) < 12.0


def test_glint_rule_keeps_a_body_and_drops_a_spike(profile):
    from analytics.deviation import glint_mask

    s = np.arange(40) * 0.12
    dev = np.zeros(40)
    dev[10:25] = -5000.0     # a body: a continuous surface
    dev[32] = 2500.0         # a glint
    g = glint_mask(np.zeros(40, np.int64), s, dev, profile.perimeter_mm, DeviationConfig())
    assert np.flatnonzero(g).tolist() == [32]
