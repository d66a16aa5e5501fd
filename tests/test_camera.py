"""Camera calibration on rendered checkerboards with a known camera (issue 6)."""
import json

import numpy as np
import pytest

from sensors.camera import Board, CalibrationError, CameraModel, calibrate
from sensors.render import calibration_views, default_camera, plane_target_pose, render_checkerboard

from pipelines.bench.targets import ACCEPTANCE

ORIGIN = (-32.0, -20.0)


@pytest.fixture(scope="module")
def views():
    cam, board = default_camera(), Board()
    rng = np.random.default_rng(5)
    imgs = [render_checkerboard(cam, board, rv, tv, noise=1.0, rng=rng) for rv, tv in calibration_views(10, seed=0)]
    plane = render_checkerboard(cam, board, *plane_target_pose(cam, board, ORIGIN), noise=1.0, rng=rng)
    return cam, board, imgs, plane


@pytest.fixture(scope="module")
def report(views):
    cam, board, imgs, plane = views
    return calibrate(imgs, [plane], board, plane_origin_mm=ORIGIN)


def test_focal_length_and_reprojection(views, report):
    truth = views[0]
    k = report.camera.K
    assert abs(k[0, 0] / truth.K[0, 0] - 1) < ACCEPTANCE.cal_focal_rel_tol
    assert abs(k[1, 1] / truth.K[1, 1] - 1) < ACCEPTANCE.cal_focal_rel_tol
    assert np.hypot(k[0, 2] - truth.K[0, 2], k[1, 2] - truth.K[1, 2]) < 2.0
    assert report.camera.intrinsics_rms_px < ACCEPTANCE.cal_rms_px
    assert report.camera.n_views >= 8


def test_laser_plane_mapping_recovered(views, report):
    """Pixels of the true camera map back to the laser plane through the calibrated model."""
    truth = views[0]
    xy = np.random.default_rng(0).uniform([-30, -40], [30, 40], (2000, 2))
    err_um = 1000 * np.linalg.norm(report.camera.pixel_to_plane(truth.plane_to_pixel(xy)) - xy, axis=1)
    assert np.percentile(err_um, 99) < 15.0
    assert report.camera.plane_rms_px < 0.15


def test_true_model_round_trip():
    cam = default_camera()
    xy = np.random.default_rng(1).uniform(-45, 45, (500, 2))
    assert np.abs(cam.pixel_to_plane(cam.plane_to_pixel(xy)) - xy).max() < 1e-6


def test_calibration_file_round_trip(tmp_path, report):
    p = report.camera.save(tmp_path / "calibration.json")
    back = CameraModel.load(p)
    np.testing.assert_allclose(back.K, report.camera.K)
    np.testing.assert_allclose(back.H, report.camera.H)
    doc = json.loads(p.read_text())
    doc["camera_matrix_px"] = [[1, 0], [0, 1]]
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    with pytest.raises(Exception, match=r"bad.json: field 'camera_matrix_px': expected shape \(3, 3\)"):
        CameraModel.load(tmp_path / "bad.json")


def test_too_few_views_is_a_clear_error(views):
    cam, board, imgs, plane = views
    blank = np.full_like(imgs[0], 100)
    with pytest.raises(CalibrationError, match="at least 3 views"):
        calibrate([imgs[0], blank, blank], [plane], board, names=["a.png", "b.png", "c.png"])


@pytest.mark.e2e  # the `bore` command end to end
def test_calibrate_cli(tmp_path, views):
    import cv2
    from typer.testing import CliRunner

    from pipelines.cli import app

    cam, _, imgs, plane = views
    files = []
    for i, im in enumerate(imgs):
        files.append(str(tmp_path / f"b{i}.png"))
        cv2.imwrite(files[-1], im)
    cv2.imwrite(str(tmp_path / "plane.png"), plane)
    out = tmp_path / "calibration.json"
    res = CliRunner().invoke(app, ["calibrate", *files, "--plane", str(tmp_path / "plane.png"), "--out", str(out),
                                   "--plane-origin-mm", f"{ORIGIN[0]},{ORIGIN[1]}"])
    assert res.exit_code == 0, res.output
    assert "reprojection rms_px" in res.output and "laser plane" in res.output
    back = CameraModel.load(out)
    assert abs(back.K[0, 0] / cam.K[0, 0] - 1) < ACCEPTANCE.cal_focal_rel_tol
    res = CliRunner().invoke(app, ["calibrate", str(tmp_path / "missing.png"), "--plane", str(tmp_path / "plane.png"),
                                   "--out", str(tmp_path / "x.json")])
    assert res.exit_code == 2 and "missing.png' does not exist" in res.output  # refused before any image is read
