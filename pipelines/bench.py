"""Benchmarks: measured figures against the issues' limits, printed as tables.

``accuracy`` simulates runs under the foundation issue's conditions and measures what the tests
assert (pose, roll, grid, foreign body, straightness, TrICP vs plain ICP), over several seeds and at
full run length, plus the wall time of each stage.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from analytics.deviation import deviation_grid
from analytics.frames import PaddedFrames, pad_frames
from analytics.registration import RegistrationConfig, register_frames
from analytics.straightness import axial_z_mm, straightness
from sensors.runformat import default_profile_path, load_profile
from sensors.simulator import LauncherModel, ScanConfig, default_foreign_body, simulate_run

JUNCTION_MARGIN_MM = 3.0


@dataclass(frozen=True)
class AccuracyRow:
    seed: int
    shots: int
    n_frames: int
    pose_p99_um: float
    roll_p99_mrad: float
    grid_p99_um: float
    fb_min_um: float
    fb_max_um: float
    side_rms_um: float
    arch_rms_um: float
    tricp_fb_offset_max_um: float
    icp_fb_offset_min_um: float
    mean_iterations: float
    register_s: float
    grid_s: float


def _padded(sim) -> PaddedFrames:
    p = sim.points
    return pad_frames(p["frame"], np.stack([p["x_mm"], p["y_mm"]], axis=1).astype(float), len(sim.frames["frame"]))


def accuracy_row(seed: int, shots: int, n_frames: int, scan: ScanConfig | None = None) -> AccuracyRow:
    """Simulate one run with a foreign body and measure every figure of the foundation issue."""
    profile = load_profile(default_profile_path())
    scan = scan or ScanConfig(n_frames=n_frames)
    launcher = LauncherModel.build("L01", profile, seed=seed,
                                   bore_length_mm=scan.z_start_mm + scan.step_mm * scan.n_frames + 50)
    fb = default_foreign_body(launcher, scan)
    sim = simulate_run(launcher, shots, np.random.default_rng([seed, shots]), scan, foreign_body=fb)
    frames = _padded(sim)
    t0 = time.perf_counter()
    reg = register_frames(frames, profile)
    t1 = time.perf_counter()
    grid = deviation_grid(frames, reg, profile)
    t2 = time.perf_counter()
    tr = sim.truth
    off = 1000 * np.hypot(reg.tx_mm - tr.tx_mm, reg.ty_mm - tr.ty_mm)
    roll = 1000 * np.abs(reg.roll_rad - tr.roll_rad)
    dense = grid.dense()
    truth = sim.truth_grid_um(grid.bins.centres_mm)
    s, z = grid.bins.centres_mm[None, :], tr.z_mm[:, None]
    edge = fb.covers(s, z, 2.0, 2 * scan.step_mm) & ~fb.covers(s, z, -2.0, -2 * scan.step_mm)
    use = np.isfinite(dense) & (grid.bins.junction_distance_mm >= JUNCTION_MARGIN_MM)[None, :] & ~edge
    inside = fb.covers(s, z, -1.0, -1.0) & np.isfinite(dense)
    zz = axial_z_mm(sim.frames["range_mm"], scan.range_offset_mm, scan.reflector_to_laser_plane_mm)
    st = straightness(zz, np.stack([sim.frames["spot_x_mm"], sim.frames["spot_y_mm"]], 1), reg.roll_rad, reg.t_mm)
    hit = np.flatnonzero(np.abs(tr.z_mm - fb.z_mm) <= 0.5 * fb.length_z_mm - 1.0)
    icp = register_frames(frames.subset(hit), profile, RegistrationConfig(method="icp"))
    off_icp = 1000 * np.hypot(icp.tx_mm - tr.tx_mm[hit], icp.ty_mm - tr.ty_mm[hit])
    return AccuracyRow(
        seed, shots, scan.n_frames, float(np.percentile(off + 40 * roll, 99)), float(np.percentile(roll, 99)),
        float(np.percentile(np.abs(dense - truth)[use], 99)), float(dense[inside].min()), float(dense[inside].max()),
        float(np.sqrt(np.mean((st.side_um - tr.side_um) ** 2))), float(np.sqrt(np.mean((st.arch_um - tr.arch_um) ** 2))),
        float(off[hit].max()), float(off_icp.min()), float(reg.iterations.mean()), t1 - t0, t2 - t1)


LIMITS = {"pose_p99_um": "<= 10", "roll_p99_mrad": "<= 0.25", "grid_p99_um": "<= 20",
          "fb_min_um": ">= -5025", "fb_max_um": "<= -4975", "side_rms_um": "<= 10", "arch_rms_um": "<= 10",
          "tricp_fb_offset_max_um": "< 10", "icp_fb_offset_min_um": "> 100"}
