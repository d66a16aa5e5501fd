"""The compiled engine: same results as the NumPy references, the Table 2 coarse variants, live
registration, and the benchmark commands (their figures are measured there, not asserted here)."""
import numpy as np
import pytest
from typer.testing import CliRunner

from analytics.deviation import DeviationConfig, deviation_grid
from analytics.registration import (COARSE_METHODS, RegistrationConfig, coarse_register, fine_register,
                                    register_frames, register_stream)
from pipelines.cli import app

from .conftest import pose_errors

REF_TOL_UM = 0.1  # kernels vs references


@pytest.fixture(scope="module")
def frames(sim600):
    """100 frames: above PARALLEL_MIN_FRAMES, so the parallel kernels run."""
    from analytics.registration import PARALLEL_MIN_FRAMES

    sel = np.arange(0, 300, 3)
    assert sel.size >= PARALLEL_MIN_FRAMES
    return sim600.padded().subset(sel)


def test_coarse_kernel_matches_reference(frames, profile):
    a = coarse_register(frames, profile, RegistrationConfig())
    b = coarse_register(frames, profile, RegistrationConfig(engine="numpy"))
    assert (a.ok == b.ok).all()
    assert 1000 * np.abs(np.c_[a.tx_mm - b.tx_mm, a.ty_mm - b.ty_mm]).max() < REF_TOL_UM
    assert 40e3 * np.abs(a.roll_rad - b.roll_rad).max() < REF_TOL_UM


@pytest.mark.parametrize("method", ["p2l", "tricp", "icp"])
def test_fine_kernel_matches_reference(frames, profile, method):
    co = coarse_register(frames, profile)
    start = (co.roll_rad, np.c_[co.tx_mm, co.ty_mm])
    a = fine_register(frames, profile, *start, RegistrationConfig(method=method))
    b = fine_register(frames, profile, *start, RegistrationConfig(method=method, engine="numpy"))
    assert 1000 * np.abs(a[1] - b[1]).max() < REF_TOL_UM
    assert 40e3 * np.abs(a[0] - b[0]).max() < REF_TOL_UM
    assert (a[3] == b[3]).all() and (a[4] == b[4]).all()
    # the serial kernel (used for a few frames) gives the same as the parallel one
    c = fine_register(frames.subset(np.arange(3)), profile, start[0][:3], start[1][:3], RegistrationConfig(method=method))
    assert np.allclose(c[1], a[1][:3], atol=1e-9)


def test_grid_kernel_matches_reference(frames, profile):
    reg = register_frames(frames, profile)
    a = deviation_grid(frames, reg, profile)
    b = deviation_grid(frames, reg, profile, DeviationConfig(engine="numpy"))
    assert np.array_equal(a.frame_pos, b.frame_pos) and np.array_equal(a.bin, b.bin)
    assert np.abs(a.deviation_um - b.deviation_um).max() < REF_TOL_UM
    assert np.array_equal(a.n_points, b.n_points)


@pytest.mark.parametrize("coarse", [c for c in COARSE_METHODS if c != "none"])
def test_table2_coarse_variants_start_close(frames, sim600, profile, coarse):
    co = coarse_register(frames, profile, RegistrationConfig(coarse=coarse), np.random.default_rng(3))
    truth = sim600.truth.subset(np.arange(0, 300, 3))
    roll_err = 1000 * np.abs(co.roll_rad - truth.roll_rad)
    off_err = 1000 * np.hypot(co.tx_mm - truth.tx_mm, co.ty_mm - truth.ty_mm)
    assert co.ok.all()
    # circle centres of short arcs are poorly placed along the rail normal: circle-only offsets are
    # mm-level, and the second pass then misplaces its windows (the method's reason for parabolas)
    circle_only = coarse.endswith("circle")
    assert np.percentile(roll_err, 90) < (15.0 if circle_only else 3.0)   # mrad, from up to 70 mrad
    assert np.percentile(off_err, 90) < (10000 if circle_only else 150)   # um


def test_ransac_is_reproducible_from_the_rng(frames, profile):
    cfg = RegistrationConfig(coarse="ransac-circle+ransac-parabola")
    a = coarse_register(frames, profile, cfg, np.random.default_rng(9))
    b = coarse_register(frames, profile, cfg, np.random.default_rng(9))
    assert np.array_equal(a.tx_mm, b.tx_mm)


def test_default_point_to_line_is_as_accurate_as_tricp(sim600, profile):
    full = sim600.padded()
    p2l = register_frames(full, profile)
    tricp = register_frames(full, profile, RegistrationConfig(method="tricp"))
    _, _, e_p2l = pose_errors(p2l, sim600.truth)
    _, _, e_tr = pose_errors(tricp, sim600.truth)
    assert np.percentile(e_p2l, 99) <= 10.0 and np.percentile(e_tr, 99) <= 10.0
    assert p2l.iterations.mean() < tricp.iterations.mean() / 3


def test_live_registration_matches_batch_and_streams(frames, profile):
    batch = register_frames(frames, profile)
    consumed = []

    def source():
        for f in range(frames.n_frames):
            consumed.append(f)
            yield (f"frame-{f}", frames.xy[f, :frames.counts[f]])

    stream = register_stream(source(), profile, chunk_frames=4)
    first = next(stream)
    assert first.key == "frame-0" and len(consumed) == 4   # yielded after one chunk, not the whole run
    poses = [first] + list(stream)
    assert [p.key for p in poses] == [f"frame-{f}" for f in range(frames.n_frames)]
    got = np.array([[p.roll_rad, p.tx_mm, p.ty_mm] for p in poses])
    assert 1000 * np.abs(got[:, 1:] - batch.t_mm).max() < REF_TOL_UM
    assert all(p.converged for p in poses)
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        list(register_stream([(0, np.zeros(5))], profile))


@pytest.mark.slow  # fresh `bore ingest` processes: ~25 s
def test_bench_commands_run(tmp_path):
    r = CliRunner().invoke(app, ["bench", "registration", "--frames", "24", "--repeats", "1", "--no-open3d"])
    assert r.exit_code == 0, r.output
    for label in ("LS-circle + LS-parabola", "RANSAC-circle + RANSAC-parabola", "p2l", "frames_per_s"):
        assert label in r.stdout
    r = CliRunner().invoke(app, ["bench", "ingest", "--frames", "20", "--batch", "2", "--sizes", "30",
                                 "--points", "2000", "--repeats", "1", "--startup-runs", "1"])
    assert r.exit_code == 0, r.output
    for figure in ("peak_rss_mb", "wall_s", "s_per_run after the first", "bore query", "target", "met",
                   "Open3D peer", "over the Open3D peer", "compute per run", "bare DuckDB", "bore --version",
                   "bore --help"):
        assert figure in r.stdout
