"""The per-run assets, on the dynamic partition ``bore_runs`` keyed by ``run_id``::

    validated_run -> registered_poses -> deviation_grid, straightness -> region_summary -> stored_run

(``region_summary`` also computes the bore's size, which needs the points, the poses and the grid,
and collects the run's results for the store: ``stored_run`` only writes, in the pool that
serialises the store's writers, and reads one input, so that Dagster's own work in that step, the
inputs loaded and their data versions asked of the instance, stays small.)

Each loads its inputs, calls ONE stage function of the service (``service.begin`` + ``validate``,
``processing.register_run`` / ``grid_run`` / ``straightness_run`` / ``summarise_run`` + ``timed_size_run``,
``service.store_run``: the stages ``service.ingest_run`` runs in order), applies that stage's checks
(``pipelines.checks.run_checks`` -> ``service.apply_checks``, which records the verdicts in the
catalog and, on a blocking failure, marks the run failed) and returns metadata. A blocking check that
fails stops the downstream assets. The stage settings are parsed once per run, by ``validated_run``,
and travel with its output (``ValidatedRun``). Intermediate results go through Dagster's default
filesystem IO manager; only ``stored_run`` writes to the store (pool ``bore_store``).
"""
# no `from __future__ import annotations`: Dagster reads the context/config/resource annotations
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable, NamedTuple

import dagster as dg
import numpy as np

from analytics.errors import BoreError, RunFormatError
from pipelines import checks, processing, service
from pipelines.config import load_pipeline_config

from .checks import check_results, check_specs, metadata
from .resources import BoreResource

RUNS = dg.DynamicPartitionsDefinition(name="bore_runs")
MAX_RETRIES = 2
RETRY = dg.RetryPolicy(max_retries=MAX_RETRIES, delay=2, backoff=dg.Backoff.EXPONENTIAL)
GROUP = "per_run"
FRONT_END = "dagster"


@dataclass(frozen=True)
class ValidatedRun:
    """The validated run and the stage settings it is processed with (read once, by validated_run)."""

    run: object  # sensors.runformat.Run
    config: object  # pipelines.config.PipelineConfig
    source: Path  # the run's folder as delivered (a raw run's, not its extraction's)


def _guard(context, catalog, run_id: str, fn: Callable):
    """Run one stage. A BoreError (bad input: deterministic) fails the run in the catalog with its
    reason and is not retried; an unexpected error is retried by the RetryPolicy and recorded as
    failed once the retries are used up."""
    try:
        return fn()
    except BoreError as exc:
        reason = service.fail(catalog, run_id, exc)
        raise dg.Failure(description=reason, allow_retries=False) from None
    except Exception as exc:
        if context.retry_number >= MAX_RETRIES:
            service.fail(catalog, run_id, exc)
        raise


def _checked(bore: BoreResource, catalog, run_id: str, stage: str, **inputs) -> list[dg.AssetCheckResult]:
    results = checks.run_checks(stage, thresholds=bore.thresholds(), **inputs)
    service.apply_checks(catalog, run_id, results)
    return check_results(results, run_id)


def _f(x) -> float:
    x = float(x)
    return x if np.isfinite(x) else float("nan")


def _worst(values: np.ndarray) -> float:
    return _f(values.flat[np.argmax(np.abs(values))]) if values.size else float("nan")


def _asset(**kw):
    return dg.asset(partitions_def=RUNS, group_name=GROUP, retry_policy=RETRY, **kw)


@_asset(check_specs=check_specs("validated_run", RUNS))
def validated_run(context: dg.AssetExecutionContext, bore: BoreResource):
    """The run read and validated against bore-run/1 (raw trolley runs extracted first; frames with
    too few points skipped and reported), with the stage settings it is processed with."""
    run_id, cat = context.partition_key, bore.catalog()
    path = bore.run_path(run_id, cat)

    def load() -> ValidatedRun:
        config = load_pipeline_config(bore.config_path)
        begun = service.begin(cat, path, config, FRONT_END)
        run = service.validate(path, config)
        if run.meta.run_id != run_id:
            exc = RunFormatError(f"expected {run_id!r} (the partition), got {run.meta.run_id!r}",
                                 file=str(path / "run.json"), field="run_id")
            if begun != run_id:
                service.fail(cat, begun, exc)
            raise exc
        service.check_launcher(bore.store(), run, source=path)  # a run_id stored under another launcher: refused
        return ValidatedRun(run, config, path.absolute())

    vr = _guard(context, cat, run_id, load)
    run = vr.run
    yield dg.Output(vr, metadata=metadata({
        "launcher_id": run.meta.launcher_id, "shot_count": run.meta.shot_count, "source": str(path),
        "frames": run.n_frames, "frames_total": run.n_frames_total, "frames_skipped": len(run.skipped),
        "points": run.n_points_total, "config_hash": vr.config.hash()}))
    yield from _checked(bore, cat, run_id, "validated_run", run=run)


@_asset(check_specs=check_specs("registered_poses", RUNS))
def registered_poses(context: dg.AssetExecutionContext, bore: BoreResource, validated_run: ValidatedRun):
    """Pose of every frame: coarse LS circle/parabola fits, then trimmed ICP."""
    run_id, cat = context.partition_key, bore.catalog()
    t0 = time.perf_counter()
    reg = _guard(context, cat, run_id, lambda: processing.register_run(validated_run.run, validated_run.config))
    rms = _f(np.nanmedian(reg.rms_um)) if reg.registered.any() else float("nan")
    yield dg.Output(reg, metadata=metadata({"frames": reg.n_frames, "rms_median_um": rms,
                                   "converged_fraction": float(reg.converged.mean()) if reg.n_frames else 0.0,
                                   "iterations_mean": _f(reg.iterations.mean()) if reg.n_frames else 0.0,
                                   "register_s": time.perf_counter() - t0}))
    yield from _checked(bore, cat, run_id, "registered_poses", run=validated_run.run, registration=reg)


@_asset(check_specs=check_specs("deviation_grid", RUNS))
def deviation_grid(context: dg.AssetExecutionContext, bore: BoreResource, validated_run: ValidatedRun,
                   registered_poses):
    """Signed deviation from the design contour per frame and contour bin (+ wear, - deposit)."""
    run_id, cat = context.partition_key, bore.catalog()
    grid = _guard(context, cat, run_id,
                  lambda: processing.grid_run(validated_run.run, registered_poses, validated_run.config))
    cov = grid.coverage()
    yield dg.Output(grid, metadata=metadata({"cells": int(grid.deviation_um.size),
                                    "coverage_median": _f(np.median(cov)) if cov.size else 0.0,
                                    "worst_deviation_um": _worst(grid.deviation_um)}))
    yield from _checked(bore, cat, run_id, "deviation_grid", grid=grid, run=validated_run.run)


@_asset(check_specs=check_specs("straightness", RUNS))
def straightness(context: dg.AssetExecutionContext, bore: BoreResource, validated_run: ValidatedRun,
                 registered_poses):
    """Straightness of the bore (eq. 8): side and arch deviation from the chord, per frame; the
    warnings say why when it cannot be computed."""
    run_id, cat = context.partition_key, bore.catalog()
    st, warnings = _guard(context, cat, run_id, lambda: processing.straightness_run(
        validated_run.run, registered_poses, validated_run.config))
    finite = np.isfinite(st.side_um).any()
    yield dg.Output((st, warnings), metadata=metadata({
        "max_abs_side_um": _f(np.nanmax(np.abs(st.side_um))) if finite else float("nan"),
        "max_abs_arch_um": _f(np.nanmax(np.abs(st.arch_um))) if np.isfinite(st.arch_um).any() else float("nan"),
        "warnings": "; ".join(warnings)}))
    yield from _checked(bore, cat, run_id, "straightness", run=validated_run.run)


@dataclass(frozen=True)
class PointCounts:
    """A run's points per frame without the points: all that the store write reads of them
    (``counts`` (F,) int, as ``PaddedFrames.counts`` / ``RaggedFrames.counts``)."""

    counts: np.ndarray


class Summaries(NamedTuple):
    """``region_summary``'s output: the run's results as the store takes them
    (``processing.finish_results``: the region summary, the bore's size, the registration's quality,
    every stage's output; the bore size's seconds in ``results.timings_s``), with the run's points
    replaced by their counts per frame (the points, ~40 MB for 833 frames x 2,000, stay
    ``validated_run``'s), and the run's folder as delivered."""

    results: object  # pipelines.processing.RunResults; results.run.points is a PointCounts
    source: Path


@_asset()
def region_summary(context: dg.AssetExecutionContext, bore: BoreResource, validated_run: ValidatedRun,
                   registered_poses, deviation_grid, straightness):
    """Per contour region: mean, 1st/99th percentile, min and max deviation (um); the bore's height
    and width per frame (``processing.timed_size_run``); and the run's results collected for the store
    (``processing.finish_results``): the run's own work, done here so that ``stored_run``, which holds
    the store's writer pool, reads one input and writes."""
    def work() -> Summaries:
        run, config = validated_run.run, validated_run.config
        summary = processing.summarise_run(deviation_grid)
        size = processing.timed_size_run(run, registered_poses, deviation_grid, config)
        st, st_warnings = straightness
        results = processing.finish_results(run, config, registered_poses, deviation_grid, st, st_warnings,
                                            summary, {}, size=size)
        return Summaries(replace(results, run=replace(run, points=PointCounts(run.points.counts))),
                         validated_run.source)

    out = _guard(context, bore.catalog(), context.partition_key, work)
    s = out.results.summary
    table = "\n".join(["| region | mean_um | p99_um | min_um |", "|---|---|---|---|"] +
                      [f"| {r} | {m:.1f} | {p:.1f} | {lo:.1f} |"
                       for r, m, p, lo in zip(s.region, s.mean_um, s.p99_um, s.min_um)])
    return dg.Output(out, metadata={"regions": len(s.region), "summary": dg.MetadataValue.md(table),
                                    "size_s": float(out.results.timings_s["size_s"])})


@_asset(pool="bore_store")
def stored_run(context: dg.AssetExecutionContext, bore: BoreResource, region_summary) -> dg.MaterializeResult:
    """The run written to the store (atomic; replaces any earlier version) and marked ingested.
    Its metadata names the launcher, which the fleet sensor refreshes. One input, ``region_summary``
    (the run's results, collected there): Dagster's own work in this step (the inputs loaded, their
    data versions asked of the instance, their events) grows with the number of inputs."""
    t0 = time.perf_counter()
    run_id, store = context.partition_key, bore.store()
    cat = bore.catalog(store)
    results = region_summary.results
    # the verdicts are in the catalog already (service.apply_checks, stage by stage)
    rep = _guard(context, cat, run_id, lambda: service.store_run(store, cat, results, region_summary.source, t0))
    return dg.MaterializeResult(metadata=metadata({
        "launcher_id": rep.launcher_id, "shot_count": rep.shot_count, "store_path": str(rep.store_path),
        "frames": rep.n_frames, "frames_skipped": rep.n_skipped, "points": results.run.n_points_total,
        "rms_median_um": _f(rep.rms_median_um), "worst_deviation_um": _worst(results.grid.deviation_um),
        "config_hash": results.config.hash(), "warnings": "; ".join(rep.warnings)}))


PER_RUN = [validated_run, registered_poses, deviation_grid, straightness, region_summary, stored_run]
