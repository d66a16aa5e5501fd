"""Compile the numba kernels once, into their on-disk cache beside the sources, before the suite starts.

``make test`` runs this before pytest, so that the suite's parallel workers (pytest-xdist) load the
cached kernels instead of each compiling them (about a minute of CPU each on a cold checkout). With a
warm cache it takes a few seconds (loading the cached kernels). It runs the kernels as the tests and
the service do: padded frames (the analytics tests), an ingest through the service (its own frame
layout), each above and below ``PARALLEL_MIN_FRAMES`` (the parallel kernels and their serial twins),
every fine method and refinement, a RANSAC coarse pass and a closest-point query.

    .venv/bin/python -m tests.warm_kernels
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    t0 = time.perf_counter()
    from analytics._kernels import PARALLEL_MIN_FRAMES
    from analytics.deviation import deviation_grid
    from analytics.registration import RegistrationConfig, register_frames
    from pipelines import service
    from sensors.runformat import default_profile_path, load_profile
    from sensors.simulator import LauncherModel, ScanConfig, save_run, simulate_run
    from storage.catalog import Catalog
    from storage.store import Store

    profile = load_profile(default_profile_path())
    launcher = LauncherModel.build("L01", profile, seed=11, bore_length_mm=2000.0)
    configs = [RegistrationConfig(), RegistrationConfig(method="tricp", refine="robust"),
               RegistrationConfig(method="icp"), RegistrationConfig(coarse="ransac-circle+ransac-parabola")]
    with tempfile.TemporaryDirectory(prefix="bore-warm-") as tmp:
        runs = []
        # the tests' small runs have 60 frames (serial twins), their larger ones 120-833 (parallel)
        for shots, n_frames in ((300, PARALLEL_MIN_FRAMES + 6), (600, PARALLEL_MIN_FRAMES - 4)):
            sim = simulate_run(launcher, shots, np.random.default_rng(n_frames),
                               ScanConfig(n_frames=n_frames, points_per_frame=600))
            frames = sim.padded()
            for config in configs:
                reg = register_frames(frames, profile, config, np.random.default_rng(0))
            deviation_grid(frames, reg, profile)
            runs.append(save_run(sim, Path(tmp) / f"L01-{shots:06d}-a"))
        profile.closest(np.array([[0.0, 10.0], [5.0, 20.0]]))
        store = Store(Path(tmp) / "store")
        report = service.ingest_runs(runs, store, Catalog(store_root=store.root))
        if report.exit_code != 0:
            print(f"warm_kernels: the warm-up ingest failed: {[r.reason for r in report.runs if not r.ok]}",
                  file=sys.stderr)
            return 1
    print(f"numba kernels compiled or loaded from their cache in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
