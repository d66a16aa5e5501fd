"""The whole-run grid refinement (``refine = "grid"``, analytics/gridrefine.py) on grids of known
truth: a pose error and a wear pattern are laid on the design's contour bins, noise and outliers
added, and what the method claims is checked: what a profile determines is recovered, what it cannot
determine (the split of edge wear between the rails) lies within the stated bound."""
import numpy as np
import pytest

from analytics.bins import ContourBins
from analytics.bore_registration import apply_correction, correct_grid, register_bore
from analytics.deviation import DeviationGrid, deviation_grid
from analytics.errors import ConfigError
from analytics.gridrefine import grid_refine
from analytics.running import masked_median, running_median
from analytics.metrics import pose_errors
from analytics.profile import RAIL_REGIONS
from analytics.registration import RegistrationConfig, register_frames
from sensors.simulator import LauncherModel, ScanConfig, simulate_run

F = 120


def _rail_u(profile, bins, rail):
    seg = profile.segments[profile.rails[rail].segment]
    on = bins.segment == profile.rails[rail].segment
    return on, np.clip(2 * (bins.centres_mm - seg.s0_mm) / seg.length_mm - 1, -1, 1)


def synthetic_grid(profile, rng, wear_um, err, noise_um=3.0, n_frames=F):
    """A dense grid over every bin: deviation = wear (F, B) + the normal effect of the pose error
    ``err`` (F, 3: mrad, um, um) + noise."""
    bins = ContourBins.for_profile(profile)
    p, n = bins.point_mm, bins.normal
    cols = np.stack([p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0], n[:, 0], n[:, 1]], axis=1)   # (B, 3)
    d = wear_um + err @ cols.T + rng.normal(0, noise_um, (n_frames, bins.n_bins))
    fpos, b = np.nonzero(np.ones_like(d, dtype=bool))
    return DeviationGrid(fpos, b, d[fpos, b], np.full(fpos.size, 10), bins, n_frames)


def pose_jitter(rng, n_frames=F):
    """The pose error the grid must find: smooth + frame-to-frame (mrad, um, um)."""
    z = np.linspace(0, 1, n_frames)[:, None]
    return np.c_[0.05 * np.sin(3 * z), 8 * np.cos(2 * z), 12 * np.sin(5 * z)] + rng.normal(0, [0.02, 3, 8], (n_frames, 3))


def rail_wear(profile, bins, upper_edge_um, lower_edge_um, centre_um=40.0, n_frames=F):
    """Outward wear on each rail: its edge level plus a centre bump, growing along the run."""
    w = np.zeros(bins.n_bins)
    for rail, edge in zip(RAIL_REGIONS, (upper_edge_um, lower_edge_um)):
        on, u = _rail_u(profile, bins, rail)
        w[on] = edge + centre_um * (1 - u[on] ** 2) ** 2 * (1.3 if rail == "upper_rail" else 0.7)
    return np.linspace(0.6, 1.0, n_frames)[:, None] * w[None, :]


def residual_error(corr, err):
    """The pose error left after the correction (F, 3) in mrad, um, um."""
    return err + np.c_[corr.d_roll_rad * 1e3, corr.d_tx_mm * 1e3, corr.d_ty_mm * 1e3]


def test_running_and_masked_median_match_numpy():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(57, 3))
    v[rng.uniform(size=v.shape) < 0.2] = np.nan
    order = rng.permutation(57)
    got = running_median(v, 11, order)
    vs = v[order]
    want = np.array([np.nanmedian(vs[max(0, i - 5):i + 6], axis=0) for i in range(57)])
    np.testing.assert_allclose(got[order], want, rtol=0, atol=1e-12)
    m = rng.uniform(size=(4, 9)) < 0.6
    x = rng.normal(size=(4, 9))
    np.testing.assert_allclose(masked_median(x, m), [np.median(x[i][m[i]]) if m[i].any() else np.nan for i in range(4)])


def test_wear_to_the_edges_equal_on_both_rails_is_not_an_offset(profile):
    """Both rails worn 60 um at their edges (current crowding, an old bore): the fixed-edge
    refinements read it as an offset; this one recovers the pose (it needs no clean edge)."""
    rng = np.random.default_rng(1)
    bins = ContourBins.for_profile(profile)
    err = pose_jitter(rng)
    grid = synthetic_grid(profile, rng, rail_wear(profile, bins, 60.0, 60.0), err)
    corr = grid_refine(grid, profile)
    left = residual_error(corr, err)
    assert corr.fitted.all()
    assert np.percentile(np.abs(left[:, 2]), 99) < 3.0          # ty, um
    assert np.percentile(np.abs(left[:, 1]), 99) < 3.0          # tx, um
    assert np.percentile(np.abs(left[:, 0]), 99) < 0.05         # roll, mrad
    # ... but the bound says how much an unequal split could move it: about the edge level
    assert 30.0 < np.median(corr.ty_split_bound_um) < 80.0


def test_unequal_edge_wear_lies_within_the_stated_bound(profile):
    """Upper rail worn 50 um at its edges, lower rail clean: not observable from a profile. The
    estimate is off by half the difference, and the stated u95 covers it."""
    rng = np.random.default_rng(2)
    bins = ContourBins.for_profile(profile)
    err = pose_jitter(rng)
    grid = synthetic_grid(profile, rng, rail_wear(profile, bins, 50.0, 0.0), err)
    corr = grid_refine(grid, profile)
    left = residual_error(corr, err)
    assert 10.0 < abs(np.median(left[:, 2])) < 30.0              # the unobservable split, um
    assert np.mean(np.abs(left[:, 2]) <= corr.ty_u95_um) >= 0.9
    hf = left[:, 2] - running_median(left[:, 2], 11)
    assert np.percentile(np.abs(hf), 99) < 4.0                  # the frame-to-frame part is determined


def test_clean_edges_give_a_sure_offset(profile):
    """Rails worn only in the middle: the split bound is small and the offset recovered."""
    rng = np.random.default_rng(3)
    bins = ContourBins.for_profile(profile)
    err = pose_jitter(rng)
    grid = synthetic_grid(profile, rng, rail_wear(profile, bins, 0.0, 0.0, centre_um=80.0), err)
    corr = grid_refine(grid, profile)
    left = residual_error(corr, err)
    assert np.percentile(np.abs(left[:, 2]), 99) < 3.0
    assert np.median(corr.ty_u95_um) < 6.0
    assert np.mean(np.abs(left[:, 2]) <= corr.ty_u95_um) >= 0.9


def test_deposits_and_a_foreign_body_get_no_weight(profile):
    rng = np.random.default_rng(4)
    bins = ContourBins.for_profile(profile)
    err = pose_jitter(rng)
    wear = rail_wear(profile, bins, 0.0, 0.0)
    ins = np.flatnonzero(np.asarray(bins.regions, dtype=object)[bins.region] == "left_insulator")
    wear[40:60, ins[5:10]] = -5000.0                           # a 5 mm body on 20 frames
    on, u = _rail_u(profile, bins, "upper_rail")
    wear[:, np.flatnonzero(on)[10:16]] -= 35.0                  # an aluminium deposit along the run
    corr = grid_refine(synthetic_grid(profile, rng, wear, err), profile)
    left = residual_error(corr, err)
    assert np.percentile(np.abs(left[:, 1:]), 99) < 3.0


def test_a_frame_without_a_rail_keeps_its_pose_and_states_no_uncertainty(profile):
    rng = np.random.default_rng(5)
    bins = ContourBins.for_profile(profile)
    err = pose_jitter(rng)
    grid = synthetic_grid(profile, rng, rail_wear(profile, bins, 0.0, 0.0), err)
    on, _ = _rail_u(profile, bins, "lower_rail")
    drop = (grid.frame_pos < 10) & on[grid.bin]
    cut = DeviationGrid(grid.frame_pos[~drop], grid.bin[~drop], grid.deviation_um[~drop], grid.n_points[~drop],
                        bins, grid.n_frames)
    corr = grid_refine(cut, profile)
    assert not corr.fitted[:10].any() and corr.fitted[10:].all()
    assert (corr.d_ty_mm[:10] == 0).all()


def test_on_a_simulated_run_and_the_moved_grid_equals_a_recomputed_one(profile):
    """Coarse + fine + grid on the simulator's 3,000-shot bore: pose p99 <= 10 um, the stated ty u95
    covers >= 90 % of frames, and the grid moved to the refined poses equals the grid computed there."""
    scan = ScanConfig(n_frames=100)
    model = LauncherModel.build("L01", profile, seed=0, bore_length_mm=scan.z_start_mm + scan.step_mm * 100 + 50)
    sim = simulate_run(model, 3000, np.random.default_rng([0, 3000]), scan)
    reg = register_bore(sim.padded(), profile, RegistrationConfig(), z_mm=sim.truth.z_mm)
    t = sim.truth
    pose = pose_errors(reg.roll_rad, reg.tx_mm, reg.ty_mm, t.roll_rad, t.tx_mm, t.ty_mm)[2]
    assert np.percentile(pose, 99) <= 10.0
    assert np.mean(np.abs(reg.ty_mm - t.ty_mm) * 1e3 <= reg.ty_u95_um) >= 0.9
    again = deviation_grid(sim.padded(), reg, profile)
    a, b = reg.grid.dense(where=reg.grid.trusted), again.dense(where=again.trusted)
    both = np.isfinite(a) & np.isfinite(b)
    assert both.sum() > 0.95 * np.isfinite(b).sum()
    # most cells agree to 0.1 um; a cell whose points cross its bin's edge when the pose moves has
    # another median (a few um, the points' noise): then neither grid is nearer the truth
    assert np.median(np.abs(a - b)[both]) < 0.1
    truth = sim.truth_grid_um(again.bins.centres_mm, again.bins.width_mm)
    err_a, err_b = np.abs(a - truth)[both], np.abs(b - truth)[both]
    assert np.percentile(err_a, 99) <= np.percentile(err_b, 99) + 0.5


def test_grid_settings_are_validated():
    with pytest.raises(ConfigError) as e:
        RegistrationConfig(grid_rail_tilt="sideways")
    assert "registration.grid_rail_tilt" in str(e.value)
    with pytest.raises(ConfigError):
        RegistrationConfig(grid_smooth_frames=0)
    assert RegistrationConfig(refine="grid").grid_refined and not RegistrationConfig(refine="grid").refined


def test_live_registration_is_coarse_and_fine_only(profile):
    """The grid needs the whole run: register_frames (and so live registration) does not run it."""
    scan = ScanConfig(n_frames=8)
    model = LauncherModel.build("L01", profile, seed=0)
    sim = simulate_run(model, 600, np.random.default_rng(0), scan)
    a = register_frames(sim.padded(), profile, RegistrationConfig())
    b = register_frames(sim.padded(), profile, RegistrationConfig(refine="none"))
    np.testing.assert_array_equal(a.ty_mm, b.ty_mm)
    assert a.ty_u95_um is None and not a.uncertainty_stated


def test_apply_correction_composes_the_rigid_motion(profile):
    scan = ScanConfig(n_frames=6)
    sim = simulate_run(LauncherModel.build("L01", profile, seed=0), 0, np.random.default_rng(0), scan)
    reg = register_frames(sim.padded(), profile, RegistrationConfig(refine="none"))
    rng = np.random.default_rng(6)
    grid = synthetic_grid(profile, rng, np.zeros((6, ContourBins.for_profile(profile).n_bins)),
                          np.zeros((6, 3)), n_frames=6)
    corr = grid_refine(grid, profile)
    moved = apply_correction(reg, corr)
    th = corr.d_roll_rad
    np.testing.assert_allclose(moved.roll_rad, reg.roll_rad + th)
    np.testing.assert_allclose(moved.tx_mm, np.cos(th) * reg.tx_mm - np.sin(th) * reg.ty_mm + corr.d_tx_mm)
    assert correct_grid(grid, corr).deviation_um.shape == grid.deviation_um.shape


def test_a_frame_turned_upside_down_is_brought_back_by_its_neighbours(profile):
    """A symmetric profile fits upside down as well as the right way up (roll off by pi): the RMS
    cannot tell, the neighbours' poses can."""
    from analytics.bore_registration import repair_mode_jumps

    scan = ScanConfig(n_frames=30)
    sim = simulate_run(LauncherModel.build("L01", profile, seed=0), 600, np.random.default_rng(3), scan)
    frames = sim.padded()
    reg = register_frames(frames, profile, RegistrationConfig())
    flipped = reg.roll_rad.copy()
    flipped[12] += np.pi
    from dataclasses import replace
    bad = replace(reg, roll_rad=flipped, tx_mm=np.where(np.arange(30) == 12, -reg.tx_mm, reg.tx_mm),
                  ty_mm=np.where(np.arange(30) == 12, -reg.ty_mm, reg.ty_mm))
    fixed, jumped = repair_mode_jumps(frames, profile, bad, RegistrationConfig())
    assert jumped[12] and jumped.sum() == 1
    assert abs(fixed.roll_rad[12] - sim.truth.roll_rad[12]) < 1e-3
    assert abs(fixed.ty_mm[12] - sim.truth.ty_mm[12]) < 0.02


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_more_difference_terms_are_not_used_where_five_fit(profile, seed):
    """Sparse profiles (600 points a frame: half the rail cells empty) of the simulator's bore, whose
    wear five terms fit: pass 1's offset moves with the model's order only by noise, so the default
    holds pass 1's own difference: the poses equal those of ``difference_terms = 0`` to the bit, the
    u95 to rounding (seven terms held there doubled the offset's error p99, docs/accuracy.md round
    5). Where five terms misfit, the guard's ``narrow-unequal-R45`` shows the other side
    (tests/test_family_guard.py)."""
    launcher = LauncherModel.build("L01", profile, seed=seed)
    sim = simulate_run(launcher, 600, np.random.default_rng([seed, 5]), ScanConfig(n_frames=80, points_per_frame=600))
    frames = sim.padded()
    reg = register_frames(frames, profile, RegistrationConfig(refine="none"))
    grid = deviation_grid(frames, reg, profile)
    a = grid_refine(grid, profile, difference_terms=0)
    b = grid_refine(grid, profile, difference_terms=7)
    np.testing.assert_array_equal(a.d_ty_mm, b.d_ty_mm)
    np.testing.assert_allclose(b.ty_u95_um, a.ty_u95_um, rtol=1e-9, atol=0)


def test_the_grid_is_computed_again_when_the_correction_slides_points_along_the_insulators():
    """A bore worn evenly to its rail edges (equal rails: the offset is determined) with eroded
    junctions, 3,000 shots. The fine pose takes the rails' wear for an offset, ~0.35 mm; the grid
    refinement corrects it. Moving the grid to the corrected pose to first order (the normal
    component) leaves out the points' slide along the insulators, which times the erosion gradient at
    the junctions read p99 51 um in those bins; the grid computed again at the refined pose reads
    the truth there (a bore outside the family's splits: docs/accuracy.md)."""
    from analytics.bore_registration import correct_grid, correction_slide_um
    from analytics.tolerances import REGRID_SLIDE_UM
    from sensors.damage import JunctionDamage, RailWear
    from sensors.family import Member, _scan, design_profile, simulate_member

    member = Member("regrid-check", "concave-R60-w50",
                    (RailWear((0.13, 0.13), "even"), JunctionDamage(0.08, deposit_um_per_shot=0.03)), _scan(10.0, 8.0, 4.0))
    sim = simulate_member(member, 3000, 7, 80)
    profile = design_profile(member.design)
    frames = sim.padded()
    reg = register_bore(frames, profile, RegistrationConfig())
    g = reg.grid
    truth = sim.truth_grid_um(g.bins.centres_mm, g.bins.width_mm)

    def insulator_p99(grid):
        names = np.asarray(grid.bins.regions, dtype=object)[grid.bins.region[grid.bin]]
        ins = grid.trusted & np.array(["insulator" in n for n in names])
        return np.percentile(np.abs(grid.deviation_um - truth[grid.frame_pos, grid.bin])[ins], 99)

    # the refinement's correction here is hundreds of um, far beyond the first-order move's reach
    fine = register_frames(frames, profile, RegistrationConfig())
    first = deviation_grid(frames, fine, profile)
    corr = grid_refine(first, profile)
    assert correction_slide_um(corr, profile) > 20 * REGRID_SLIDE_UM
    assert insulator_p99(correct_grid(first, corr)) > 25.0       # the first-order move: the error
    assert insulator_p99(g) < 15.0                               # computed again: the truth
