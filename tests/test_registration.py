"""Registration recovers known poses under the issue's conditions (noise, outliers, occlusion,
roll up to 4 degrees, offset up to 2 mm, a worn bore)."""
import numpy as np
import pytest

from analytics.errors import DegenerateFitError
from analytics.registration import RegistrationConfig, coarse_register, fine_register, register_frame, register_frames
from sensors.simulator import LauncherModel, ScanConfig, simulate_run

from pipelines.bench.targets import ACCEPTANCE

from .conftest import pose_errors


@pytest.fixture(scope="module")
def reg600(sim600, profile):
    return register_frames(sim600.padded(), profile)


def test_truth_poses_span_the_issue_conditions(sim600):
    t = sim600.truth
    assert np.rad2deg(np.abs(t.roll_rad)).max() > 2.5
    assert max(np.abs(t.tx_mm).max(), np.abs(t.ty_mm).max()) > 1.0


def test_tricp_recovers_poses(reg600, sim600):
    off, roll, pose = pose_errors(reg600, sim600.truth)
    assert reg600.converged.all()
    assert np.percentile(pose, 99) <= ACCEPTANCE.pose_p99_um
    assert np.percentile(roll, 99) <= ACCEPTANCE.roll_p99_mrad
    assert (reg600.status == "ok").all()
    assert np.isfinite(reg600.rms_um).all()


def test_coarse_registration_is_close_and_fine_improves_it(reg600, sim600):
    t = sim600.truth
    c_off = 1000 * np.hypot(reg600.coarse_tx_mm - t.tx_mm, reg600.coarse_ty_mm - t.ty_mm)
    c_roll = 1000 * np.abs(reg600.coarse_roll_rad - t.roll_rad)
    assert reg600.coarse_ok.all()
    assert np.percentile(c_off, 99) < 60      # um
    assert np.percentile(c_roll, 99) < 2.0    # mrad, from 4 degrees = 70 mrad
    off, roll, _ = pose_errors(reg600, t)
    assert np.median(off) < np.median(c_off) / 2
    assert np.median(roll) < np.median(c_roll) / 2


def test_convex_profile_with_fillets(convex_profile):
    launcher = LauncherModel.build("L07", convex_profile, seed=2)
    sim = simulate_run(launcher, 600, np.random.default_rng(5), ScanConfig(n_frames=120))
    reg = register_frames(sim.padded(), convex_profile)
    _, roll, pose = pose_errors(reg, sim.truth)
    assert np.percentile(pose, 99) <= ACCEPTANCE.pose_p99_um
    assert np.percentile(roll, 99) <= ACCEPTANCE.roll_p99_mrad


def test_foreign_body_trimmed_icp_vs_plain_icp(sim_fb, profile):
    """The method's Fig. 11: a foreign body drags plain ICP, not TrICP."""
    fb = sim_fb.truth.foreign_body
    z = sim_fb.truth.z_mm
    hit = np.abs(z - fb.z_mm) <= 0.5 * fb.length_z_mm - 1.0
    assert hit.sum() >= 3
    frames = sim_fb.padded().subset(np.flatnonzero(hit))
    truth = sim_fb.truth.subset(hit)
    tricp = register_frames(frames, profile, RegistrationConfig(method="tricp"))
    icp = register_frames(frames, profile, RegistrationConfig(method="icp"))
    off_tr, _, _ = pose_errors(tricp, truth)
    off_icp, _, _ = pose_errors(icp, truth)
    assert off_tr.max() < ACCEPTANCE.tricp_fb_offset_um
    assert off_icp.min() > ACCEPTANCE.icp_fb_offset_um


def test_compiled_engine_matches_numpy_reference(sim600, profile):
    frames = sim600.padded().subset(np.arange(0, 300, 10))
    cfg = RegistrationConfig()
    co = coarse_register(frames, profile, cfg)
    start = (co.roll_rad, np.stack([co.tx_mm, co.ty_mm], 1))
    a = fine_register(frames, profile, *start, cfg)
    b = fine_register(frames, profile, *start, RegistrationConfig(engine="numpy"))
    assert np.abs(a[1] - b[1]).max() * 1000 < 0.1          # offset, um
    assert np.abs(a[0] - b[0]).max() * 40 * 1000 < 0.1     # roll at 40 mm, um
    assert (a[3] == b[3]).all()


def test_plain_icp_is_pulled_by_outliers_but_tricp_is_not(sim600, profile):
    frames = sim600.padded().subset(np.arange(0, 300, 5))
    t = sim600.truth
    sel = np.arange(0, 300, 5)
    icp = register_frames(frames, profile, RegistrationConfig(method="icp"))
    tricp = register_frames(frames, profile)
    e_icp = 1000 * np.hypot(icp.tx_mm - t.tx_mm[sel], icp.ty_mm - t.ty_mm[sel])
    e_tr = 1000 * np.hypot(tricp.tx_mm - t.tx_mm[sel], tricp.ty_mm - t.ty_mm[sel])
    assert np.median(e_icp) > 2 * np.median(e_tr)


def test_method_stopping_rule_alone_is_available(sim600, profile):
    """step_rule="off" is the method's rule (decrease of J below 0.1 um) on its own: fewer iterations."""
    frames = sim600.padded().subset(np.arange(0, 300, 10))
    strict = register_frames(frames, profile, RegistrationConfig(method="tricp"))
    method = register_frames(frames, profile, RegistrationConfig(method="tricp", step_rule="off"))
    assert method.iterations.mean() < strict.iterations.mean()
    assert method.converged.all()
    assert RegistrationConfig().effective_step_tol_um == float("inf")       # p2l: the method's rule
    assert RegistrationConfig(method="tricp").effective_step_tol_um == 0.1  # point-to-point: step rule on


def test_degenerate_frame_fails_with_a_reason(profile):
    with pytest.raises(DegenerateFitError, match="fewer than 3 points"):
        register_frame(np.array([[0.0, 40.0], [1.0, 40.0]]), profile)


def test_identity_start_still_converges_without_coarse(sim600, profile):
    frames = sim600.padded().subset(np.arange(0, 300, 15))
    reg = register_frames(frames, profile, RegistrationConfig(coarse="none"))
    off, roll, pose = pose_errors(reg, sim600.truth.subset(np.arange(0, 300, 15)))
    assert np.percentile(pose, 99) <= ACCEPTANCE.pose_p99_um
