"""Helpers shared by the benchmarks: best-of-N timing, simulated runs (pose errors: ``analytics.metrics``)."""
from __future__ import annotations

import time

import numpy as np

from sensors.runformat import default_profile_path, load_profile
from sensors.simulator import LauncherModel, ScanConfig, SimulatedRun, simulate_run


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
