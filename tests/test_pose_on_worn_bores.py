"""Issue 12: pose error p99 <= 10 um on worn bores, 0 to 3,000 shots, against the simulator's truth:
the default (``refine = "grid"``, :mod:`analytics.gridrefine`) and the per-frame wear-aware refinement
(:mod:`analytics.refine`); the per-frame kernel against its reference. (Bores shaped otherwise than
the simulator's: tests/test_family_guard.py.)"""
import numpy as np
import pytest

from analytics.frames import apply_pose, pad_frames
from analytics.metrics import pose_errors
from analytics.bore_registration import register_bore
from analytics.refine import refine_register_compiled, refine_register_reference
from analytics.registration import RegistrationConfig, register_frames
from pipelines.bench.targets import ACCEPTANCE
from sensors.simulator import LauncherModel, ScanConfig, simulate_run

N_FRAMES = 300
SEEDS = (0, 1, 2)


def simulated(profile, seed, shots, n_frames=N_FRAMES):
    """A run of launcher L01 built from ``seed`` as ``bore bench accuracy`` simulates it."""
    scan = ScanConfig(n_frames=n_frames)
    model = LauncherModel.build("L01", profile, seed=seed,
                                bore_length_mm=scan.z_start_mm + scan.step_mm * n_frames + 50)
    return simulate_run(model, shots, np.random.default_rng([seed, shots]), scan)


def pose_p99_um(sim, reg):
    t = sim.truth
    return float(np.percentile(pose_errors(reg.roll_rad, reg.tx_mm, reg.ty_mm, t.roll_rad, t.tx_mm, t.ty_mm)[2], 99))


@pytest.fixture(scope="module")
def worn(profile):
    return {seed: simulated(profile, seed, 3000) for seed in SEEDS}


def register(sim, profile, refine="grid"):
    """The run's registration as ingest does it (``register_bore``), with ``refine``."""
    return register_bore(sim.padded(), profile, RegistrationConfig(refine=refine), z_mm=sim.truth.z_mm)


@pytest.mark.parametrize("refine", ["grid", "wear"])
@pytest.mark.parametrize("seed", SEEDS)
def test_pose_error_at_3000_shots(worn, profile, seed, refine):
    sim = worn[seed]
    reg = register(sim, profile, refine)
    assert pose_p99_um(sim, reg) <= ACCEPTANCE.pose_p99_um
    # the offset is not the wear: no run-wide bias in y
    assert abs(np.median(reg.ty_mm - sim.truth.ty_mm)) * 1000.0 < 3.0


def test_the_fine_stage_alone_reads_wear_as_an_offset(worn, profile):
    """Without the refinement (the pose of issue 12's report) the worst launcher is far off: the
    test above would fail."""
    worst = max(pose_p99_um(worn[s], register_frames(worn[s].padded(), profile, RegistrationConfig(refine="none")))
                for s in SEEDS)
    assert worst > 2 * ACCEPTANCE.pose_p99_um


@pytest.mark.parametrize("refine", ["grid", "wear"])
@pytest.mark.parametrize("shots", [0, 600, 1500])
def test_pose_error_from_new_to_worn(profile, shots, refine):
    sim = simulated(profile, 1, shots, 150)
    # new bore: the per-frame fit reads 2-3 um; the grid's wear model (17 more terms per frame) 3.2 um
    # (seed 1, 150 frames): the price of not assuming clean rail edges, within the 10 um target
    new_limit = 3.0 if refine == "wear" else 4.0
    assert pose_p99_um(sim, register(sim, profile, refine)) <= (new_limit if shots == 0 else 8.0)


@pytest.mark.parametrize("refine", ["wear", "robust"])
@pytest.mark.parametrize("shots", [0, 3000])
def test_refine_kernel_matches_reference(profile, refine, shots):
    sim = simulated(profile, 1, shots, 40)
    frames = sim.padded()
    cfg = RegistrationConfig(refine=refine)
    start = register_frames(frames, profile, RegistrationConfig(refine="none"))
    a = refine_register_compiled(frames, profile, start.roll_rad, start.t_mm, cfg)
    b = refine_register_reference(frames, profile, start.roll_rad, start.t_mm, cfg)
    np.testing.assert_allclose(a[0] * 40.0, b[0] * 40.0, atol=1e-4)      # 0.1 um at the rail (mm)
    np.testing.assert_allclose(a[1], b[1], atol=1e-4)
    np.testing.assert_allclose(a[2], b[2], atol=0.1)
    np.testing.assert_array_equal(a[3], b[3])
    assert bool(a[3].any()) == (refine == "wear" and shots == 3000)   # the wear terms only where there is wear


def test_a_frame_without_one_rail_is_still_refined(profile):
    """A rail with no points (cut off) leaves its wear terms at zero, the pose from the rest."""
    sim = simulated(profile, 0, 600, 8)
    frames = sim.padded()
    start = register_frames(frames, profile, RegistrationConfig(refine="none"))
    seg = profile.segments[profile.rails["lower_rail"].segment]
    cur = apply_pose(frames.xy, sim.truth.roll_rad, np.stack([sim.truth.tx_mm, sim.truth.ty_mm], 1))
    s = profile.closest_reference(cur[frames.mask]).s_mm
    keep = ~((s >= seg.s0_mm) & (s < seg.s1_mm))
    fi = np.repeat(np.arange(frames.n_frames), frames.counts)[keep]
    cut = pad_frames(fi, frames.xy[frames.mask][keep], frames.n_frames)
    out = [run(cut, profile, start.roll_rad, start.t_mm, RegistrationConfig(refine="wear"))
           for run in (refine_register_compiled, refine_register_reference)]
    for roll, t, _, _ in out:
        assert np.isfinite(roll).all() and np.isfinite(t).all()
        err = pose_errors(roll, t[:, 0], t[:, 1], sim.truth.roll_rad, sim.truth.tx_mm, sim.truth.ty_mm)[2]
        assert err.max() < 20.0
    np.testing.assert_allclose(out[0][1], out[1][1], atol=1e-4)
