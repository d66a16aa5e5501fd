"""The one processing path of a run, in small stages: validated run -> poses -> deviation grid ->
straightness -> region summary, and the bore's size (height and width, ``analytics.boresize``) from
the poses and the grid's events. Pure glue over ``analytics/``; ``pipelines.service`` calls these
stages for every front end (``bore ingest``, the demo, the Dagster assets)."""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from analytics.boresize import BoreSize, SizeSummary, bore_size, flag_size_events, size_summary
from analytics.deviation import DeviationGrid, RegionSummary, deviation_grid, region_summary
from analytics.errors import DegenerateFitError
from analytics.events import flag_events
from analytics.quality import RegistrationQuality, registration_quality
from analytics.bore_registration import register_bore
from analytics.registration import RegistrationResult
from analytics.straightness import Straightness, axial_z_mm, straightness
from analytics.uncertainty import PoseUncertainty, with_uncertainty
from sensors.runformat import Run

from .config import PipelineConfig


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
    quality: RegistrationQuality
    size: BoreSize
    size_summary: SizeSummary


def frame_z_mm(run: Run) -> np.ndarray:
    """Axial position of each kept frame (eq. 4)."""
    return axial_z_mm(run.range_mm, run.meta.range_offset_mm, run.meta.trolley.reflector_to_laser_plane_mm)


def register_run(run: Run, config: PipelineConfig) -> RegistrationResult:
    return register_bore(run.points, run.profile, config.registration, config.deviation, frame_z_mm(run))


def grid_run(run: Run, reg: RegistrationResult, config: PipelineConfig) -> DeviationGrid:
    """The deviation grid, glints dropped, with its event cells flagged (``analytics.events``) and each
    cell's 95 % uncertainty (``analytics.uncertainty``: NaN while the registration states none). With
    ``refine = "grid"`` the registration computed the grid already (and moved it to its poses)."""
    grid = reg.grid if reg.grid is not None and reg.grid_config == config.deviation else None
    if grid is None:
        grid = deviation_grid(run.points, reg, run.profile, config.deviation)
    return with_uncertainty(flag_events(grid, config.events), reg)


def straightness_run(run: Run, reg: RegistrationResult,
                     config: PipelineConfig = PipelineConfig()) -> tuple[Straightness, tuple[str, ...]]:
    """Straightness of a run; when it cannot be computed (fewer than two frames with a spot) the
    values are NaN and the reason is returned as a warning."""
    z = frame_z_mm(run)
    try:
        return straightness(z, run.spot_xy_mm, reg.roll_rad, reg.t_mm, PoseUncertainty.from_registration(reg),
                            config.straightness), ()
    except DegenerateFitError as exc:
        nan = np.full(run.n_frames, np.nan)
        return Straightness(z, nan, nan, nan, nan), (f"straightness not computed: {exc}",)


def summarise_run(grid: DeviationGrid) -> RegionSummary:
    """Per contour region: mean, 1st/99th percentile, min and max deviation (um) of the usable cells
    (trusted, not events)."""
    return region_summary(grid)


def size_run(run: Run, reg: RegistrationResult, grid: DeviationGrid, config: PipelineConfig) -> BoreSize:
    """The bore's height and width per frame and position, cells under a deviation event flagged."""
    return flag_size_events(bore_size(run.points, reg, run.profile, config.size), run.profile, grid)


def timed_size_run(run: Run, reg: RegistrationResult, grid: DeviationGrid,
                   config: PipelineConfig) -> tuple[BoreSize, float]:
    """:func:`size_run` and the seconds it took (a run's ``size_s``)."""
    t0 = time.perf_counter()
    size = size_run(run, reg, grid, config)
    return size, time.perf_counter() - t0


def finish_results(run: Run, config: PipelineConfig, reg: RegistrationResult, grid: DeviationGrid,
                   st: Straightness, st_warnings: tuple[str, ...], summary: RegionSummary,
                   timings_s: dict, size: tuple[BoreSize, float] | None = None) -> RunResults:
    """Collect the stages' outputs into ``RunResults`` (with the run's warnings). The bore's size is
    computed here from the poses and the grid (:func:`timed_size_run`) unless ``size`` brings it
    (Dagster computes it in its ``region_summary`` step, outside the store write): every front end
    comes through here."""
    warnings = tuple(st_warnings)
    n_bad = int((~reg.converged).sum())
    if n_bad:
        warnings += (f"{n_bad} frame(s) did not converge or could not be registered",)
    size, size_s = size if size is not None else timed_size_run(run, reg, grid, config)
    return RunResults(run, config, frame_z_mm(run), reg, grid, st, summary, warnings, dict(timings_s, size_s=size_s),
                      registration_quality(grid), size, size_summary(size))


def process_run(run: Run, config: PipelineConfig = PipelineConfig(),
                gate: Callable[..., None] | None = None) -> RunResults:
    """Register, grid, straightness and summarise a validated run.

    ``gate(stages, run=, registration=, grid=)``, when given, is called after the stages that have
    run-quality checks, in the order Dagster runs them: ``("registered_poses",)`` after the
    registration, then ``("deviation_grid", "straightness")`` once both are computed (they are
    siblings downstream of the poses). It raises to refuse the run (``pipelines.service`` applies the
    checks of ``pipelines.checks`` through it)."""
    t0 = time.perf_counter()
    reg = register_run(run, config)
    t1 = time.perf_counter()
    if gate is not None:
        gate(("registered_poses",), run=run, registration=reg)
    grid = grid_run(run, reg, config)
    t2 = time.perf_counter()
    st, warnings = straightness_run(run, reg, config)
    if gate is not None:
        gate(("deviation_grid", "straightness"), run=run, registration=reg, grid=grid)
    summary = summarise_run(grid)
    t3 = time.perf_counter()
    return finish_results(run, config, reg, grid, st, warnings, summary,
                          {"register_s": t1 - t0, "grid_s": t2 - t1, "straightness_summary_s": t3 - t2})
