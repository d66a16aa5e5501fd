"""``bore bench extraction`` and ``bore bench trolley``: the trolley side's throughput (stripe and
spot extraction on rendered 1280 x 1024 frames) and the accuracy of the whole path from pixels to
the deviation grid on the virtual trolley's frames of known bores (limits: ``ACCEPTANCE``)."""
from __future__ import annotations

import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from analytics.deviation import deviation_grid
from analytics.frames import pad_frames
from analytics.metrics import pose_errors
from analytics.registration import register_frames
from sensors.camera import Board, calibrate
from sensors.extraction import ExtractionConfig, extract_frame
from sensors.render import (RenderConfig, calibration_views, default_camera, plane_target_pose,
                            render_checkerboard, render_run_frames)
from sensors.runformat import default_profile_path, load_profile
from sensors.simulator import LauncherModel, ScanConfig, simulate_run

from .targets import ACCEPTANCE, BENCH_TARGETS

def bench_extraction(frames: int = 120, distinct: int = 12, seed: int = 0) -> list[dict]:
    """Extraction throughput on rendered 1280 x 1024 frames: in memory with 1 and 2 threads, and
    from the raw run's PGM files (read and decode included) with 2 threads."""
    prof = load_profile(default_profile_path())
    sim = simulate_run(LauncherModel.build("L01", prof, seed=seed), 600, np.random.default_rng(seed),
                       ScanConfig(n_frames=distinct, points_per_frame=100))
    cam = default_camera()
    imgs = [im for _, im in render_run_frames(sim, cam, np.random.default_rng(seed + 1))]
    work = [imgs[k % len(imgs)] for k in range(frames)]
    extract_frame(work[0], cam)  # warm-up
    rows = []
    for workers in (1, 2):
        t0 = time.perf_counter()
        with ThreadPoolExecutor(workers) as pool:
            n_pts = sum(len(e.xy_mm) for e in pool.map(lambda im: extract_frame(im, cam), work))
        dt = time.perf_counter() - t0
        rows.append(_throughput_row("in memory", workers, frames, dt, n_pts))
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for k, im in enumerate(imgs):
            p = Path(tmp) / f"{k:06d}.pgm"
            cv2.imwrite(str(p), im)
            paths.append(p)
        files = [paths[k % len(paths)] for k in range(frames)]
        t0 = time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            n_pts = sum(len(e.xy_mm) for e in pool.map(
                lambda p: extract_frame(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), cam), files))
        dt = time.perf_counter() - t0
        rows.append(_throughput_row("PGM files", 2, frames, dt, n_pts))
    return rows


def _throughput_row(source: str, workers: int, frames: int, dt: float, n_pts: int) -> dict:
    target = BENCH_TARGETS["extraction_frames_per_s"]
    return {"input": source, "workers": workers, "frames": frames, "seconds": round(dt, 3),
            "frames_per_s": round(frames / dt, 1), "ms_per_frame": round(1000 * dt / frames, 2),
            "points_per_frame": round(n_pts / frames), "target_frames_per_s": target.text(),
            "met": target.met(frames / dt)}


def bench_rendered_accuracy(seed: int, frames: int = 60, shots: int = 600, render_cfg=None,
                            calibrated: bool = False, extract_cfg=None) -> dict:
    """Accuracy of the whole path from pixels to the deviation grid on the virtual trolley's frames
    of a known bore: render, extract (with the true camera, or with one calibrated from rendered
    checkerboards when ``calibrated``), register, grid, and compare with the simulator's truth."""
    prof = load_profile(default_profile_path())
    model = LauncherModel.build("L01", prof, seed=seed, bore_length_mm=2000.0)
    sim = simulate_run(model, shots, np.random.default_rng([seed, 6]),
                       ScanConfig(n_frames=frames, points_per_frame=100, step_mm=1800.0 / frames))
    truth_cam = default_camera()
    cam = truth_cam
    row = {"seed": seed, "frames": frames, "camera": "calibrated" if calibrated else "true"}
    if calibrated:
        board = Board()
        rng = np.random.default_rng([seed, 7])
        imgs = [render_checkerboard(truth_cam, board, rv, tv, noise=1.0, rng=rng) for rv, tv in calibration_views(12, seed)]
        origin = (-32.0, -20.0)
        plane = render_checkerboard(truth_cam, board, *plane_target_pose(truth_cam, board, origin), noise=1.0, rng=rng)
        rep = calibrate(imgs, [plane], board, plane_origin_mm=origin)
        cam = rep.camera
        row.update(focal_err_pct=round(100 * (cam.K[0, 0] / truth_cam.K[0, 0] - 1), 4),
                   cal_rms_px=round(cam.intrinsics_rms_px, 4), plane_rms_px=round(cam.plane_rms_px, 4))
    fi, xy, spots = [], [], []
    for r, img in render_run_frames(sim, truth_cam, np.random.default_rng([seed, 8]), render_cfg or RenderConfig()):
        ex = extract_frame(img, cam, extract_cfg or ExtractionConfig())
        fi.append(np.full(len(ex.xy_mm), r))
        xy.append(ex.xy_mm)
        spots.append(ex.spot_mm)
    frames_p = pad_frames(np.concatenate(fi), np.concatenate(xy), frames)
    reg = register_frames(frames_p, prof)
    grid = deviation_grid(frames_p, reg, prof)
    dense = grid.dense()
    truth = sim.truth_grid_um(grid.bins.centres_mm, grid.bins.width_mm)
    use = np.isfinite(dense) & (grid.bins.junction_distance_mm >= ACCEPTANCE.junction_margin_mm)[None, :]
    err = np.abs(dense - truth)[use]
    true_spot = np.column_stack([sim.frames["spot_x_mm"], sim.frames["spot_y_mm"]])
    spot_err = 1000 * np.linalg.norm(np.asarray(spots) - true_spot, axis=1)
    off = pose_errors(reg.roll_rad, reg.tx_mm, reg.ty_mm, sim.truth.roll_rad, sim.truth.tx_mm, sim.truth.ty_mm)[0]
    row.update(points_per_frame=int(np.median(frames_p.counts)), grid_p50_um=round(float(np.percentile(err, 50)), 2),
               grid_p99_um=round(float(np.percentile(err, 99)), 2), offset_p99_um=round(float(np.percentile(off, 99)), 2),
               spot_max_um=round(float(np.nanmax(spot_err)), 2))
    return row


def worst_rows(rows: list[dict]) -> list[dict]:
    """Per figure of ``bench_rendered_accuracy`` rows: the worst value, its ACCEPTANCE limit, met."""
    a = ACCEPTANCE
    limits = {"grid_p99_um": a.rendered_grid_p99_um, "spot_max_um": a.spot_err_um,
              "focal_err_pct": 100 * a.cal_focal_rel_tol, "cal_rms_px": a.cal_rms_px}
    out = []
    for name, limit in limits.items():
        values = [abs(r[name]) for r in rows if name in r]
        if values:
            out.append({"figure": name, "worst": max(values), "limit": f"<= {limit:g}", "met": max(values) <= limit})
    return out
