"""Helpers shared by the benchmarks: pose errors against the truth, best-of-N timing, simulated runs."""
from __future__ import annotations

import time

import numpy as np

from sensors.runformat import default_profile_path, load_profile
from sensors.simulator import LauncherModel, ScanConfig, SimulatedRun, simulate_run


# TODO use analytics.metrics.pose_errors (being added on branch i10-analytics); same signature and formula
def pose_errors(roll_rad, tx_mm, ty_mm, true_roll_rad, true_tx_mm, true_ty_mm, lever_mm: float = 40.0):
    """Per frame: (offset error um, roll error mrad, pose error um = offset + lever_mm x roll)."""
    offset_um = 1000 * np.hypot(np.asarray(tx_mm) - true_tx_mm, np.asarray(ty_mm) - true_ty_mm)
    roll_mrad = 1000 * np.abs(np.asarray(roll_rad) - true_roll_rad)
    return offset_um, roll_mrad, offset_um + lever_mm * roll_mrad


def timed(fn, repeats: int):
    """(best wall time of ``repeats`` calls in s, the last call's result)."""
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def simulated(n_frames: int, points: int = 2000, shots: int = 300, seed: int = 0) -> SimulatedRun:
    """A run of launcher L01 under the foundation issue's conditions (the default ScanConfig)."""
    profile = load_profile(default_profile_path())
    launcher = LauncherModel.build("L01", profile, seed=seed)
    scan = ScanConfig(n_frames=n_frames, points_per_frame=points)
    return simulate_run(launcher, shots, np.random.default_rng([seed, shots]), scan)
