"""Shared fixtures: profiles and simulated runs with known truth.

The acceptance limits the tests assert are ``pipelines.bench.targets.ACCEPTANCE`` (also printed by
``bore bench accuracy`` and ``bore bench trolley``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from analytics import metrics
from analytics.profile import BoreProfile
from sensors.profiles import rail_insulator_profile
from sensors.runformat import default_profile_path, load_profile
from sensors.simulator import LauncherModel, ScanConfig, default_foreign_body, save_run, simulate_run

SHARED_PROFILE = Path(__file__).resolve().parents[1].parent / "shared" / "profiles" / "concave-R60-w50.json"

# the test conditions: 300-800 frames, ~2000 points, 8-10 um noise, 0.5-1 % outliers,
# a 6-8 degree occluded sector, roll up to 4 degrees, offset up to 2 mm
SCAN = ScanConfig(n_frames=300, points_per_frame=2000, point_noise_um=10.0, outlier_fraction=0.008,
                  occlusion_deg=7.0, max_roll_deg=4.0, max_offset_mm=2.0)


@pytest.fixture(scope="session")
def profile() -> BoreProfile:
    return load_profile(default_profile_path())


@pytest.fixture(scope="session")
def launcher(profile) -> LauncherModel:
    # a short launcher, so that the 300-frame (1.8 m) test scans see its whole side and arch bow
    return LauncherModel.build("L01", profile, seed=11, bore_length_mm=2000.0)


@pytest.fixture(scope="session")
def sim600(launcher):
    """A run at 600 shots (worn rails, deposits, pits) under the issue's conditions."""
    return simulate_run(launcher, 600, np.random.default_rng(600), SCAN)


@pytest.fixture(scope="session")
def sim_fb(launcher):
    """A run at 300 shots with a 5 mm foreign body on the left insulator."""
    return simulate_run(launcher, 300, np.random.default_rng(301), SCAN,
                        foreign_body=default_foreign_body(launcher, SCAN))


@pytest.fixture(scope="session")
def convex_profile() -> BoreProfile:
    return BoreProfile.from_dict(rail_insulator_profile("convex-R80-w44-fillet", width_mm=44, rail_radius_mm=80,
                                                        apex_height_mm=36, convex=True, fillet_mm=1.5))


def pose_errors(reg, truth):
    """(offset error um, roll error mrad, pose error um = offset + 40 mm x roll) per frame."""
    return metrics.pose_errors(reg.roll_rad, reg.tx_mm, reg.ty_mm, truth.roll_rad, truth.tx_mm, truth.ty_mm)


@pytest.fixture()
def small_run(tmp_path_factory, launcher):
    """A small valid run directory on disk (60 frames), written fresh for each test."""
    sim = simulate_run(launcher, 300, np.random.default_rng(7), ScanConfig(n_frames=60, points_per_frame=600))
    d = tmp_path_factory.mktemp("runs") / "L01-000300-a"
    save_run(sim, d)
    return d


#: the order in which files start, heaviest kind first (longest-processing-time-first scheduling): a
#: file's kind is that of its heaviest test. `make test` measured 2026-12-24: the slow and distributed
#: files take 50-140 s each, the Dagster / S3 / PostgreSQL ones 35-80 s, the end-to-end ones up to 50 s
KIND_ORDER = (("slow", "soak", "distributed"), ("dagster", "s3", "postgres"), ("e2e",))


def _kind(item) -> int:
    return next((k for k, names in enumerate(KIND_ORDER) if any(item.get_closest_marker(n) for n in names)),
                len(KIND_ORDER))


def pytest_collection_modifyitems(config, items):
    """The heaviest files first (each file's tests in their order, files of one kind by name): `make
    test`'s workers (pytest-xdist, ``--dist loadfile --no-loadscope-reorder``: xdist would otherwise
    reorder the files by their number of tests) then start the long files at once instead of ending on
    them."""
    kind: dict = {}
    for item in items:
        kind[item.path] = min(kind.get(item.path, len(KIND_ORDER)), _kind(item))
    items.sort(key=lambda item: kind[item.path])
