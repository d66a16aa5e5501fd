"""Stripe and spot extraction on the virtual trolley's rendered frames, the raw run format and
ingesting a raw run (issue 6): pixels -> laser-plane mm -> registration -> deviation grid, with truth."""
import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from analytics.errors import RunFormatError
from pipelines.processing import process_run
from sensors.extraction import extract_frame
from sensors.raw import extract_raw_run, is_raw_run, read_raw_run, write_raw_run
from sensors.render import RenderConfig, default_camera, render_run_frames, true_curve_plane_mm
from sensors.runformat import read_run
from sensors.simulator import ScanConfig, simulate_run

from pipelines.bench.targets import ACCEPTANCE

SCAN6 = ScanConfig(n_frames=30, points_per_frame=100, step_mm=30.0)


@pytest.fixture(scope="module")
def rendered(launcher, tmp_path_factory):
    """A worn bore (600 shots) seen by the virtual trolley: raw run -> extracted bore-run/1 run."""
    sim = simulate_run(launcher, 600, np.random.default_rng(61), SCAN6)
    cam = default_camera()
    root = tmp_path_factory.mktemp("raw")
    frames = ((r, im, sim.frames["range_mm"][r], sim.frames["t_s"][r])
              for r, im in render_run_frames(sim, cam, np.random.default_rng(62)))
    raw = write_raw_run(root / "L01-000600-a", sim.meta, launcher.profile, cam, frames)
    out = extract_raw_run(raw, root / "extracted")
    return sim, cam, raw, out


def _point_errors_um(sim, row, xy):
    d, _ = cKDTree(true_curve_plane_mm(sim, row, 0.002)).query(xy)
    return 1000 * d


def test_grid_error_from_rendered_frames(rendered):
    sim, _, _, out = rendered
    res = process_run(read_run(out))
    grid = res.grid
    dense = grid.dense()
    truth = sim.truth_grid_um(grid.bins.centres_mm, grid.bins.width_mm)
    use = np.isfinite(dense) & (grid.bins.junction_distance_mm >= ACCEPTANCE.junction_margin_mm)[None, :]
    assert use.sum() > 0.8 * use.size * 0.85  # a 7 degree sector is missing in every frame
    err = np.abs(dense - truth)[use]
    assert np.percentile(err, 99) <= ACCEPTANCE.rendered_grid_p99_um
    assert truth.max() > 80  # the bore really is worn


def test_spot_centre(rendered):
    sim, _, _, out = rendered
    run = read_run(out)
    true = np.column_stack([sim.frames["spot_x_mm"], sim.frames["spot_y_mm"]])
    err_um = 1000 * np.linalg.norm(run.spot_xy_mm - true, axis=1)
    assert np.all(np.isfinite(err_um))
    assert err_um.max() < ACCEPTANCE.spot_err_um


def test_points_are_on_the_true_surface(rendered):
    sim, cam, raw, _ = rendered
    img = np.asarray(__import__("cv2").imread(str(read_raw_run(raw).images[3]), 0))
    ex = extract_frame(img, cam)
    err = _point_errors_um(sim, 3, ex.xy_mm)
    assert len(err) > 1500
    assert np.median(err) < 12.0


@pytest.mark.parametrize("case", ["saturated", "clean", "strong_reflections"])
def test_extraction_robustness(launcher, case):
    sim = simulate_run(launcher, 300, np.random.default_rng(70), ScanConfig(n_frames=2, points_per_frame=100))
    cfg = {"saturated": RenderConfig(exposure=900.0),  # most of the stripe clipped at 255
           "clean": RenderConfig(speckle=0.0, noise=0.0, reflections=0, occlusion_deg=None),
           "strong_reflections": RenderConfig(reflections=6, reflection_level=0.6)}[case]
    cam = default_camera()
    (_, img), = list(render_run_frames(sim, cam, np.random.default_rng(71), cfg, rows=[1]))
    if case == "saturated":
        assert (img == 255).mean() > 0.003
    ex = extract_frame(img, cam)
    err = _point_errors_um(sim, 1, ex.xy_mm)
    assert np.median(err) < {"clean": 3.0}.get(case, 12.0)
    # stray points are few: TrICP trims a quarter
    assert np.mean(err > 200) < 0.05
    true_spot = np.array([sim.frames["spot_x_mm"][1], sim.frames["spot_y_mm"][1]])
    assert 1000 * np.linalg.norm(ex.spot_mm - true_spot) < ACCEPTANCE.spot_err_um


def test_missing_sector_gives_no_points_there(launcher):
    sim = simulate_run(launcher, 0, np.random.default_rng(72), ScanConfig(n_frames=2, points_per_frame=100))
    cam = default_camera()
    cfg = RenderConfig(occlusion_deg=40.0, reflections=0)
    (_, img), = list(render_run_frames(sim, cam, np.random.default_rng(3), cfg, rows=[0]))
    ex = extract_frame(img, cam)
    centre = np.asarray(sim.launcher.profile.centroid) - [sim.truth.tx_mm[0], sim.truth.ty_mm[0]]
    ang = np.rad2deg(np.arctan2(ex.xy_mm[:, 1] - centre[1], ex.xy_mm[:, 0] - centre[0]))
    hist, _ = np.histogram(ang, bins=36, range=(-180, 180))
    assert (hist == 0).sum() >= 2          # the 40 degree gap
    assert (hist > 0).sum() >= 30


def test_no_stripe_no_points():
    cam = default_camera()
    img = np.full((1024, 1280), 5, np.uint8)
    ex = extract_frame(img, cam)
    assert len(ex.xy_mm) == 0 and np.all(np.isnan(ex.spot_mm))


def test_raw_run_format(rendered, tmp_path):
    import shutil

    _, _, raw, _ = rendered
    assert is_raw_run(raw)
    rr = read_raw_run(raw)
    assert rr.frame.size == SCAN6.n_frames and len(rr.images) == SCAN6.n_frames
    bad = tmp_path / "bad"
    shutil.copytree(raw, bad)
    (bad / "DONE").unlink()
    with pytest.raises(RunFormatError, match="DONE marker is missing"):
        read_raw_run(bad)
    (bad / "DONE").write_text("")
    meta = json.loads((bad / "run.json").read_text())
    meta["shot_count"] = -3
    (bad / "run.json").write_text(json.dumps(meta))
    with pytest.raises(RunFormatError, match=r"bad/run.json: field 'shot_count'"):
        read_raw_run(bad)
    meta["shot_count"] = 3
    (bad / "run.json").write_text(json.dumps(meta))
    (bad / "images" / rr.images[4].name).unlink()
    with pytest.raises(RunFormatError, match="1 image\\(s\\) missing"):
        read_raw_run(bad)


@pytest.mark.e2e  # a store end to end
def test_ingest_accepts_a_raw_run(rendered, tmp_path):
    from tests.helpers import ingest, ingest_ok
    from storage.store import Store

    _, _, raw, _ = rendered
    st = Store(tmp_path / "store")
    rep = ingest_ok(raw, st)
    assert rep.n_frames == SCAN6.n_frames
    n = st.query("SELECT count(*) AS n FROM deviation").to_pylist()[0]["n"]
    assert n > 0.8 * SCAN6.n_frames * 200


@pytest.mark.e2e  # the `bore` command end to end
def test_extract_cli_and_ingest_cli(rendered, tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app

    _, _, raw, _ = rendered
    res = CliRunner().invoke(app, ["extract", str(raw), str(tmp_path / "out")])
    assert res.exit_code == 0, res.output
    run = read_run(tmp_path / "out")
    assert run.n_frames == SCAN6.n_frames and "extraction" in run.meta.raw
    res = CliRunner().invoke(app, ["extract", str(tmp_path / "nope"), str(tmp_path / "out2")])
    assert res.exit_code == 2 and "nope' does not exist" in res.output and not (tmp_path / "out2").exists()
