"""The one processing path of a run: validated run -> poses -> deviation grid -> straightness ->
region summary. ``bore ingest`` and the Dagster assets both call these functions."""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from analytics.deviation import DeviationConfig, DeviationGrid, RegionSummary, deviation_grid, region_summary
from analytics.errors import ConfigError, DegenerateFitError
from analytics.registration import RegistrationConfig, RegistrationResult, register_frames
from analytics.straightness import Straightness, axial_z_mm, straightness
from sensors.runformat import MIN_POINTS_PER_FRAME, Run


@dataclass(frozen=True)
class PipelineConfig:
    """Effective configuration of every stage; stored with each run's results."""

    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    deviation: DeviationConfig = field(default_factory=DeviationConfig)
    min_points_per_frame: int = MIN_POINTS_PER_FRAME

    def as_dict(self) -> dict:
        return asdict(self)

    def hash(self) -> str:
        """Short, stable hash of the configuration (changes when any setting changes)."""
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_dict(cls, doc: dict) -> "PipelineConfig":
        reg = {k: v for k, v in doc.get("registration", {}).items() if k != "step_rule_effective"}
        try:
            return cls(RegistrationConfig(**reg),
                       DeviationConfig(**doc.get("deviation", {})),
                       int(doc.get("min_points_per_frame", MIN_POINTS_PER_FRAME)))
        except TypeError as exc:
            raise ConfigError(f"unknown or malformed setting: {exc}") from None


@dataclass(frozen=True)
class RunResults:
    """Everything computed for one run."""

    run: Run
    config: PipelineConfig
    z_mm: np.ndarray
    registration: RegistrationResult
    grid: DeviationGrid
    straightness: Straightness
    summary: RegionSummary
    warnings: tuple[str, ...]
    timings_s: dict


def frame_z_mm(run: Run) -> np.ndarray:
    """Axial position of each kept frame (eq. 4)."""
    return axial_z_mm(run.range_mm, run.meta.range_offset_mm, run.meta.trolley.reflector_to_laser_plane_mm)


def register_run(run: Run, config: PipelineConfig) -> RegistrationResult:
    return register_frames(run.points, run.profile, config.registration)


def grid_run(run: Run, reg: RegistrationResult, config: PipelineConfig) -> DeviationGrid:
    return deviation_grid(run.points, reg, run.profile, config.deviation)


def straightness_run(run: Run, reg: RegistrationResult) -> tuple[Straightness, tuple[str, ...]]:
    """Straightness of a run; when it cannot be computed (fewer than two frames with a spot) the
    values are NaN and the reason is returned as a warning."""
    z = frame_z_mm(run)
    try:
        return straightness(z, run.spot_xy_mm, reg.roll_rad, reg.t_mm), ()
    except DegenerateFitError as exc:
        nan = np.full(run.n_frames, np.nan)
        return Straightness(z, nan, nan, nan, nan), (f"straightness not computed: {exc}",)


def finish_results(run: Run, config: PipelineConfig, reg: RegistrationResult, grid: DeviationGrid,
                   st: Straightness, st_warnings: tuple[str, ...], summary: RegionSummary,
                   timings_s: dict) -> RunResults:
    """Collect the stages' outputs into ``RunResults`` (with the run's warnings)."""
    warnings = tuple(st_warnings)
    n_bad = int((~reg.converged).sum())
    if n_bad:
        warnings += (f"{n_bad} frame(s) did not converge or could not be registered",)
    return RunResults(run, config, frame_z_mm(run), reg, grid, st, summary, warnings, dict(timings_s))


def process_run(run: Run, config: PipelineConfig = PipelineConfig()) -> RunResults:
    """Register, grid, straightness and summarise a validated run."""
    t0 = time.perf_counter()
    reg = register_run(run, config)
    t1 = time.perf_counter()
    grid = grid_run(run, reg, config)
    t2 = time.perf_counter()
    st, warnings = straightness_run(run, reg)
    summary = region_summary(grid)
    t3 = time.perf_counter()
    return finish_results(run, config, reg, grid, st, warnings, summary,
                          {"register_s": t1 - t0, "grid_s": t2 - t1, "straightness_summary_s": t3 - t2})
