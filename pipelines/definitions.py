"""Dagster definitions of the service: ``dagster dev -m pipelines.definitions``.

Per-run assets live on the dynamic partition ``bore_runs`` keyed by ``run_id``::

    validated_run -> registered_poses -> deviation_grid -> straightness -> region_summary -> stored_run
                                                                  (fleet)  stored_run -> wear_trends, maintenance_alerts

Each is a few lines around the SAME stage functions as ``bore ingest`` (``pipelines.processing``,
``pipelines.ingest``). Intermediate results (numpy-heavy frozen dataclasses) travel through Dagster's
default filesystem IO manager (pickles under ``$DAGSTER_HOME/storage``); only ``stored_run`` writes
to the store, under the store's writer lock, atomically, replacing any earlier version of the run.

Settings come from the environment when the module is loaded: ``BORE_STORE`` (store, default
./bore-store), ``BORE_INBOX`` (the folder the trolley drops runs into, default ./inbox),
``BORE_CATALOG_URL`` (default SQLite in the store) and ``BORE_CONFIG`` (JSON stage settings).
"""

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

import dagster as dg
import numpy as np

from analytics.errors import BoreError

RUNS = dg.DynamicPartitionsDefinition(name="bore_runs")
MAX_RETRIES = 2
RETRY = dg.RetryPolicy(max_retries=MAX_RETRIES, delay=2, backoff=dg.Backoff.EXPONENTIAL)
GROUP = "per_run"


@dataclass(frozen=True)
class CheckLimits:
    """Limits of the per-run asset checks (one place). Blocking checks stop the run's downstream assets."""

    max_rms_median_um: float = 20.0        # registration: median trimmed RMS over frames
    min_converged_fraction: float = 0.95   # registration: frames that converged
    min_coverage_median: float = 0.30      # deviation grid: median fraction of 1 mm contour bins filled per frame
    #                                        (600 points a frame fill ~0.49, 2000 fill more; a half-blind laser less)
    min_spot_fraction: float = 0.90        # straightness: frames with a visible spot (warning only)
    max_skipped_fraction: float = 0.10     # run reader: frames skipped (too few points, bad range)


LIMITS = CheckLimits()


class BoreResource(dg.ConfigurableResource):
    """Where the store, the inbox and the catalog are, and the stage settings file."""

    store_dir: str = "bore-store"
    inbox_dir: str = "inbox"
    catalog_url: Optional[str] = None
    config_path: Optional[str] = None

    @classmethod
    def from_env(cls) -> "BoreResource":
        return cls(store_dir=os.environ.get("BORE_STORE") or "bore-store",
                   inbox_dir=os.environ.get("BORE_INBOX") or "inbox",
                   catalog_url=os.environ.get("BORE_CATALOG_URL") or None,
                   config_path=os.environ.get("BORE_CONFIG") or None)

    def store(self):
        from storage.store import open_store

        return open_store(self.store_dir)  # a folder, or s3://bucket/prefix

    def catalog(self):
        from storage.catalog import Catalog

        return Catalog(self.catalog_url, store_root=self.store_dir)

    def pipeline_config(self):
        from pipelines.processing import PipelineConfig

        from analytics.errors import ConfigError

        if not self.config_path:
            return PipelineConfig()
        try:
            doc = json.loads(Path(self.config_path).read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot read the settings: {exc}", file=self.config_path) from None
        return PipelineConfig.from_dict(doc)

    def run_path(self, run_id: str, catalog=None) -> Path:
        """The run's folder: where the catalog saw it, else ``INBOX/run_id``."""
        row = (catalog or self.catalog()).run(run_id)
        if row and row.get("source_path") and Path(row["source_path"]).is_dir():
            return Path(row["source_path"])
        return Path(self.inbox_dir).absolute() / run_id


# ---------------------------------------------------------------------------- helpers
def _guard(context, catalog, run_id: str, fn: Callable):
    """Run one stage. A BoreError (bad input: deterministic) fails the run in the catalog with its
    reason and is not retried; an unexpected error is retried by the RetryPolicy and recorded as
    failed once the retries are used up."""
    try:
        return fn()
    except BoreError as exc:
        catalog.failed(run_id, str(exc))
        raise dg.Failure(description=str(exc), allow_retries=False) from None
    except Exception as exc:
        if context.retry_number >= MAX_RETRIES:
            catalog.failed(run_id, f"unexpected {type(exc).__name__}: {exc}")
        raise


def _checks(catalog, run_id: str, asset: str, results: list[tuple]):
    """Yield AssetCheckResults from (name, passed, metadata, description, blocking); the first failed
    blocking check fails the run in the catalog (its downstream assets will not run)."""
    failed_reason = None
    out = []
    for name, passed, meta, description, blocking in results:
        sev = dg.AssetCheckSeverity.ERROR if blocking else dg.AssetCheckSeverity.WARN
        out.append(dg.AssetCheckResult(check_name=name, passed=bool(passed), severity=sev, metadata=meta,
                                       description=description))
        if blocking and not passed and failed_reason is None:
            failed_reason = f"check {asset}.{name} failed: {description}"
    if failed_reason:
        catalog.failed(run_id, failed_reason)
    return out


def _spec(name: str, asset: str, description: str, blocking: bool = True) -> dg.AssetCheckSpec:
    return dg.AssetCheckSpec(name=name, asset=asset, description=description, blocking=blocking)


def _f(x) -> float:
    x = float(x)
    return x if np.isfinite(x) else float("nan")


# ---------------------------------------------------------------------------- per-run assets
@dg.asset(partitions_def=RUNS, group_name=GROUP, retry_policy=RETRY,
          check_specs=[_spec("z_strictly_increasing", "validated_run", "axial position z_mm increases frame to frame"),
                       _spec("frames_skipped", "validated_run",
                             f"at most {LIMITS.max_skipped_fraction:.0%} of frames skipped")])
def validated_run(context: dg.AssetExecutionContext, bore: BoreResource):
    """The run read and validated against bore-run/1 (frames with too few points skipped and reported)."""
    from pipelines.processing import frame_z_mm
    from sensors.runformat import read_run

    run_id, cat = context.partition_key, bore.catalog()
    cfg = _guard(context, cat, run_id, bore.pipeline_config)
    path = bore.run_path(run_id, cat)
    cat.started(run_id, str(path), cfg.hash(), "dagster")
    run = _guard(context, cat, run_id, lambda: read_run(path, min_points_per_frame=cfg.min_points_per_frame))
    if run.meta.run_id != run_id:
        msg = f"{path / 'run.json'}: field 'run_id': expected {run_id!r} (the partition), got {run.meta.run_id!r}"
        cat.failed(run_id, msg)
        raise dg.Failure(description=msg, allow_retries=False)
    z = frame_z_mm(run)
    dz = np.diff(z)
    skipped = len(run.skipped) / max(run.n_frames_total, 1)
    yield dg.Output(run, metadata={
        "launcher_id": run.meta.launcher_id, "shot_count": run.meta.shot_count, "source": str(path),
        "frames": run.n_frames, "frames_total": run.n_frames_total, "frames_skipped": len(run.skipped),
        "points": run.n_points_total, "z_span_mm": _f(z[-1] - z[0]) if z.size else 0.0})
    yield from _checks(cat, run_id, "validated_run", [
        ("z_strictly_increasing", bool(dz.size == 0 or np.all(dz > 0)),
         {"min_step_mm": _f(dz.min()) if dz.size else 0.0, "non_increasing_steps": int((dz <= 0).sum())},
         f"{int((dz <= 0).sum())} step(s) where z_mm does not increase", True),
        ("frames_skipped", skipped <= LIMITS.max_skipped_fraction,
         {"frames_skipped": len(run.skipped), "fraction": _f(skipped)},
         f"{len(run.skipped)} of {run.n_frames_total} frames skipped ({skipped:.1%}, "
         f"limit {LIMITS.max_skipped_fraction:.0%})", True)])


@dg.asset(partitions_def=RUNS, group_name=GROUP, retry_policy=RETRY,
          check_specs=[_spec("registration_rms", "registered_poses",
                             f"median trimmed RMS <= {LIMITS.max_rms_median_um} um"),
                       _spec("registration_converged", "registered_poses",
                             f"at least {LIMITS.min_converged_fraction:.0%} of frames converged")])
def registered_poses(context: dg.AssetExecutionContext, bore: BoreResource, validated_run):
    """Pose of every frame: coarse LS circle/parabola fits, then trimmed ICP."""
    from pipelines.processing import register_run

    run_id, cat = context.partition_key, bore.catalog()
    t0 = time.perf_counter()
    reg = _guard(context, cat, run_id, lambda: register_run(validated_run, bore.pipeline_config()))
    rms = _f(np.nanmedian(reg.rms_um)) if reg.registered.any() else float("nan")
    conv = float(reg.converged.mean()) if reg.n_frames else 0.0
    yield dg.Output(reg, metadata={"frames": reg.n_frames, "rms_median_um": rms,
                                   "rms_p99_um": _f(np.nanpercentile(reg.rms_um, 99)) if reg.registered.any() else rms,
                                   "converged_fraction": conv, "iterations_mean": _f(reg.iterations.mean()),
                                   "register_s": time.perf_counter() - t0})
    yield from _checks(cat, run_id, "registered_poses", [
        ("registration_rms", np.isfinite(rms) and rms <= LIMITS.max_rms_median_um, {"rms_median_um": rms},
         f"median rms_um {rms:.2f} (limit {LIMITS.max_rms_median_um})", True),
        ("registration_converged", conv >= LIMITS.min_converged_fraction, {"converged_fraction": conv},
         f"{conv:.1%} of frames converged (limit {LIMITS.min_converged_fraction:.0%})", True)])


@dg.asset(partitions_def=RUNS, group_name=GROUP, retry_policy=RETRY,
          check_specs=[_spec("contour_coverage", "deviation_grid",
                             f"median per-frame coverage of the contour >= {LIMITS.min_coverage_median:.0%}")])
def deviation_grid(context: dg.AssetExecutionContext, bore: BoreResource, validated_run, registered_poses):
    """Signed deviation from the design contour per frame and contour bin (+ wear, - deposit)."""
    from pipelines.processing import grid_run

    run_id, cat = context.partition_key, bore.catalog()
    grid = _guard(context, cat, run_id, lambda: grid_run(validated_run, registered_poses, bore.pipeline_config()))
    cov = _f(np.median(grid.coverage())) if grid.coverage().size else 0.0
    dev = grid.deviation_um
    worst = _f(dev[np.argmax(np.abs(dev))]) if dev.size else float("nan")
    yield dg.Output(grid, metadata={"cells": int(dev.size), "coverage_median": cov, "worst_deviation_um": worst,
                                    "p99_abs_deviation_um": _f(np.percentile(np.abs(dev), 99)) if dev.size else 0.0})
    yield from _checks(cat, run_id, "deviation_grid", [
        ("contour_coverage", cov >= LIMITS.min_coverage_median, {"coverage_median": cov},
         f"median coverage {cov:.1%} (limit {LIMITS.min_coverage_median:.0%})", True)])


@dg.asset(partitions_def=RUNS, group_name=GROUP, retry_policy=RETRY,
          check_specs=[_spec("spot_visibility", "straightness",
                             f"the muzzle laser spot is seen on >= {LIMITS.min_spot_fraction:.0%} of frames",
                             blocking=False)])
def straightness(context: dg.AssetExecutionContext, bore: BoreResource, validated_run, registered_poses):
    """Straightness of the bore (eq. 8): side and arch deviation from the chord, per frame."""
    from pipelines.processing import straightness_run

    run_id, cat = context.partition_key, bore.catalog()
    st, warnings = _guard(context, cat, run_id, lambda: straightness_run(validated_run, registered_poses))
    seen = float(np.isfinite(validated_run.spot_xy_mm).all(axis=1).mean()) if validated_run.n_frames else 0.0
    yield dg.Output((st, warnings), metadata={
        "max_abs_side_um": _f(np.nanmax(np.abs(st.side_um))) if np.isfinite(st.side_um).any() else float("nan"),
        "max_abs_arch_um": _f(np.nanmax(np.abs(st.arch_um))) if np.isfinite(st.arch_um).any() else float("nan"),
        "spot_fraction": seen, "warnings": "; ".join(warnings)})
    yield from _checks(cat, run_id, "straightness", [
        ("spot_visibility", seen >= LIMITS.min_spot_fraction, {"spot_fraction": seen},
         f"spot seen on {seen:.1%} of frames (limit {LIMITS.min_spot_fraction:.0%})", False)])


@dg.asset(partitions_def=RUNS, group_name=GROUP, retry_policy=RETRY)
def region_summary(context: dg.AssetExecutionContext, deviation_grid):
    """Per contour region: mean, 1st/99th percentile, min and max deviation (um)."""
    from analytics.deviation import region_summary as summarise

    s = summarise(deviation_grid)
    table = "\n".join(["| region | mean_um | p99_um | min_um |", "|---|---|---|---|"] +
                      [f"| {r} | {m:.1f} | {p:.1f} | {lo:.1f} |"
                       for r, m, p, lo in zip(s.region, s.mean_um, s.p99_um, s.min_um)])
    return dg.Output(s, metadata={"regions": len(s.region), "summary": dg.MetadataValue.md(table)})


@dg.asset(partitions_def=RUNS, group_name=GROUP, retry_policy=RETRY, pool="bore_store")
def stored_run(context: dg.AssetExecutionContext, bore: BoreResource, validated_run, registered_poses,
               deviation_grid, straightness, region_summary) -> dg.MaterializeResult:
    """The run written to the store (atomic; replaces any earlier version) and marked ingested."""
    from pipelines.ingest import record_ingested, report_for, store_results
    from pipelines.processing import finish_results

    run_id, cat = context.partition_key, bore.catalog()
    t0 = time.perf_counter()
    st, st_warnings = straightness
    results = finish_results(validated_run, bore.pipeline_config(), registered_poses, deviation_grid, st,
                             st_warnings, region_summary, {})
    where = _guard(context, cat, run_id, lambda: store_results(bore.store(), results, validated_run.path.absolute()))
    rep = report_for(results, where, time.perf_counter() - t0)
    record_ingested(cat, rep, results)
    dev = deviation_grid.deviation_um
    return dg.MaterializeResult(metadata={
        "store_path": str(where), "frames": rep.n_frames, "frames_skipped": rep.n_skipped,
        "points": validated_run.n_points_total, "rms_median_um": _f(rep.rms_median_um),
        "worst_deviation_um": _f(dev[np.argmax(np.abs(dev))]) if dev.size else float("nan"),
        "config_hash": results.config.hash(), "warnings": "; ".join(rep.warnings)})


PER_RUN = [validated_run, registered_poses, deviation_grid, straightness, region_summary, stored_run]


# ---------------------------------------------------------------------------- fleet assets
@dg.asset(deps=[stored_run], group_name="fleet", retry_policy=RETRY)
def wear_trends(context: dg.AssetExecutionContext, bore: BoreResource) -> dg.MaterializeResult:
    """Every launcher's trends, forecasts, findings, wear-rate map and alerts recomputed from its stored
    runs against the limits file (``pipelines.fleet.refresh_launcher``, as ``bore ingest`` does)."""
    from pipelines.fleet import load_limits, refresh_launcher

    store = bore.store()
    limits = load_limits(store.root, None)
    launchers = store.query("SELECT DISTINCT launcher_id FROM runs ORDER BY 1").column(0).to_pylist()
    counts = {lid: refresh_launcher(store, lid, limits) for lid in launchers}
    t = store.query("SELECT launcher_id, region, metric, rate_um_per_shot, n_runs, forecast_shot_count FROM "
                    "wear_trends WHERE metric = 'p99_um' ORDER BY launcher_id, region").to_pylist()
    md = "\n".join(["| launcher | region | p99 rate_um_per_shot | n_runs | forecast_shot_count |", "|---|---|---|---|---|"] +
                    [f"| {r['launcher_id']} | {r['region']} | {(r['rate_um_per_shot'] or float('nan')):.4f} | "
                     f"{r['n_runs']} | {r['forecast_shot_count']} |" for r in t])
    n_runs = store.query("SELECT count(*) AS n FROM runs").to_pylist()[0]["n"]
    return dg.MaterializeResult(metadata={"runs_in_store": int(n_runs), "launchers": len(launchers),
                                          "trends": sum(c["trends"] for c in counts.values()),
                                          "findings": sum(c["findings"] for c in counts.values()),
                                          "limits": limits.source, "p99_rates": dg.MetadataValue.md(md)})


@dg.asset(deps=[wear_trends], group_name="fleet", retry_policy=RETRY)
def maintenance_alerts(context: dg.AssetExecutionContext, bore: BoreResource) -> dg.MaterializeResult:
    """The store's alerts (limits file over each launcher's history) mirrored into the catalog, and
    each launcher's latest region summaries against the catalog's own thresholds."""
    from pipelines.fleet import alert_records

    store, cat = bore.store(), bore.catalog()
    launchers = store.query("SELECT DISTINCT launcher_id FROM runs").column(0).to_pylist()
    mirrored = cat.sync_alerts(alert_records(store), launchers)
    latest = store.query(
        "SELECT * FROM region_summary WHERE (launcher_id, shot_count) IN "
        "(SELECT launcher_id, max(shot_count) FROM runs GROUP BY launcher_id)").to_pylist()
    counts = cat.evaluate_alerts(latest)
    return dg.MaterializeResult(metadata={**{f"limits_{k}": v for k, v in mirrored.items()},
                                          **{f"thresholds_{k}": v for k, v in counts.items()},
                                          "thresholds": len(cat.thresholds())})


FLEET = [wear_trends, maintenance_alerts]

ingest_job = dg.define_asset_job("ingest_run_job", selection=dg.AssetSelection.assets(*PER_RUN),
                                 executor_def=dg.in_process_executor,
                                 description="Ingest one inspection run (a partition of bore_runs).")
reprocess_job = dg.define_asset_job("reprocess_launcher_job", selection=dg.AssetSelection.assets(*PER_RUN),
                                    executor_def=dg.in_process_executor,
                                    description="Re-process runs of a launcher's history (requested by "
                                                "config_change_sensor when the effective config changes).")
# The per-run assets with each step in its own process (deviation grid and straightness side by side);
# several runs of it at once are how a deployment ingests a campaign in parallel (see README, Scale-out).
parallel_ingest_job = dg.define_asset_job(
    "ingest_run_multiprocess_job", selection=dg.AssetSelection.assets(*PER_RUN),
    executor_def=dg.multiprocess_executor,
    description="Ingest one inspection run, each step in its own process (multiprocess executor).")
fleet_job = dg.define_asset_job("fleet_job", selection=dg.AssetSelection.assets(*FLEET),
                                executor_def=dg.in_process_executor,
                                description="Wear trends and maintenance alerts over every stored run.")


# ---------------------------------------------------------------------------- sensors and schedule
def complete_runs(inbox: Path) -> list[tuple[str, Path, dict]]:
    """(run_id, folder, run.json) of every complete run (``DONE`` present) in the inbox, by name.
    The run_id is run.json's, else the folder name (the run then fails with the reason)."""
    if not inbox.is_dir():
        return []
    out = []
    for d in sorted(p for p in inbox.iterdir() if p.is_dir()):
        if not (d / "DONE").exists():
            continue
        try:
            doc = json.loads((d / "run.json").read_text())
            doc = doc if isinstance(doc, dict) else {}
        except (OSError, ValueError):
            doc = {}
        rid = doc.get("run_id") if isinstance(doc.get("run_id"), str) and doc.get("run_id") else d.name
        out.append((rid, d.absolute(), doc))
    return out


def _record_received(cat, rid: str, path: Path, doc: dict) -> None:
    shots = doc.get("shot_count")
    cat.received(rid, str(path), doc.get("launcher_id") if isinstance(doc.get("launcher_id"), str) else None,
                 shots if isinstance(shots, int) and not isinstance(shots, bool) else None,
                 doc.get("campaign") if isinstance(doc.get("campaign"), str) else None)


@dg.sensor(job=ingest_job, minimum_interval_seconds=5, default_status=dg.DefaultSensorStatus.RUNNING)
def inbox_sensor(context: dg.SensorEvaluationContext, bore: BoreResource):
    """Watches the inbox for complete runs (DONE present): adds their partitions and requests their
    ingestion once (run_key ingest:<run_id>). The cursor is the set of run ids already handled, so a
    run is never requested twice, and one that lands while a tick runs is picked up by the next tick
    (nothing is skipped by time). A run the catalog shows ingested after its DONE was written is not
    requested again (e.g. when the cursor starts empty over runs `bore ingest` or the demo took)."""
    seen = set(json.loads(context.cursor)["seen"]) if context.cursor else set()
    new, done_before, cat = [], [], None
    for rid, path, doc in complete_runs(Path(bore.inbox_dir)):
        if rid in seen or rid in {n for n, _ in new} or rid in done_before:
            continue
        cat = cat or bore.catalog()
        row = cat.run(rid)
        if row and row["status"] == "ingested" and row["finished_at"] and \
                row["finished_at"].timestamp() > (path / "DONE").stat().st_mtime:
            done_before.append(rid)  # already ingested (by `bore ingest`, the demo, or a lost cursor)
            continue
        _record_received(cat, rid, path, doc)
        new.append((rid, path))
    cursor = json.dumps({"seen": sorted(seen | {r for r, _ in new} | set(done_before))})
    if not new:
        return dg.SensorResult(skip_reason="no new complete runs in the inbox", cursor=cursor)
    ids = [rid for rid, _ in new]
    return dg.SensorResult(
        run_requests=[dg.RunRequest(run_key=f"ingest:{rid}", partition_key=rid, tags={"bore/source": str(p)})
                      for rid, p in new],
        dynamic_partitions_requests=[RUNS.build_add_request(ids)],
        cursor=cursor)


IN_PROGRESS = [dg.DagsterRunStatus.QUEUED, dg.DagsterRunStatus.NOT_STARTED, dg.DagsterRunStatus.STARTING,
               dg.DagsterRunStatus.STARTED]


@dg.sensor(job=fleet_job, minimum_interval_seconds=10, default_status=dg.DefaultSensorStatus.RUNNING)
def fleet_sensor(context: dg.SensorEvaluationContext):
    """After runs are stored, refresh wear trends and maintenance alerts: once per new ``stored_run``
    materialisation (cursor: the storage id of the latest one handled), waiting while ingest runs are
    still queued or running so that a campaign's burst of runs gives one refresh, not one per run."""
    recs = context.instance.fetch_materializations(dg.AssetKey("stored_run"), limit=1).records
    latest = recs[0].storage_id if recs else 0
    if latest <= int(context.cursor or 0):
        return dg.SensorResult(skip_reason="no run stored since the last refresh", cursor=context.cursor)
    busy = context.instance.get_runs_count(dg.RunsFilter(job_name=ingest_job.name, statuses=IN_PROGRESS))
    if busy:
        return dg.SensorResult(skip_reason=f"waiting for {busy} ingest run(s) to finish", cursor=context.cursor)
    return dg.SensorResult(run_requests=[dg.RunRequest(run_key=f"fleet:{latest}")], cursor=str(latest))


@dg.sensor(job=reprocess_job, minimum_interval_seconds=60, default_status=dg.DefaultSensorStatus.RUNNING)
def config_change_sensor(context: dg.SensorEvaluationContext, bore: BoreResource):
    """When the effective configuration changes (BORE_CONFIG), re-process every ingested run whose stored
    config hash differs, launcher by launcher (run_key reprocess:<run_id>:<hash>, so once per change)."""
    current = bore.pipeline_config().hash()
    stale = [r for r in bore.catalog().runs(status="ingested") if r["config_hash"] != current]
    if not stale:
        return dg.SensorResult(skip_reason=f"every ingested run has config {current}")
    ids = [r["run_id"] for r in stale]
    return dg.SensorResult(
        run_requests=[dg.RunRequest(run_key=f"reprocess:{r['run_id']}:{current}", partition_key=r["run_id"],
                                    tags={"bore/launcher": str(r["launcher_id"]), "bore/config_hash": current})
                      for r in stale],
        dynamic_partitions_requests=[RUNS.build_add_request(ids)])


@dg.schedule(job=ingest_job, cron_schedule="0 2 * * *", execution_timezone="UTC",
             default_status=dg.DefaultScheduleStatus.STOPPED)
def after_campaign_sweep(context: dg.ScheduleEvaluationContext, bore: BoreResource):
    """Nightly sweep after a campaign: any complete run in the inbox that the catalog does not show as
    ingested or failed (missed, interrupted or stuck) is (re)requested, once per night."""
    cat, day = bore.catalog(), context.scheduled_execution_time.strftime("%Y-%m-%d")
    pending = []
    for rid, path, doc in complete_runs(Path(bore.inbox_dir)):
        row = cat.run(rid)
        if row is None or row["status"] in ("received", "processing"):
            _record_received(cat, rid, path, doc)
            pending.append(rid)
    if not pending:
        return dg.SkipReason("nothing pending in the inbox")
    context.instance.add_dynamic_partitions(RUNS.name, pending)
    return [dg.RunRequest(run_key=f"sweep:{day}:{rid}", partition_key=rid) for rid in pending]


def build_definitions(bore: BoreResource | None = None) -> dg.Definitions:
    return dg.Definitions(
        assets=PER_RUN + FLEET,
        jobs=[ingest_job, reprocess_job, fleet_job, parallel_ingest_job],
        sensors=[inbox_sensor, fleet_sensor, config_change_sensor],
        schedules=[after_campaign_sweep],
        resources={"bore": bore or BoreResource.from_env()},
    )


defs = build_definitions()


def reconstruct_parallel_ingest_job():
    """The multiprocess ingest job, rebuilt from the environment in each step's process
    (``dg.reconstructable(reconstruct_parallel_ingest_job)``)."""
    return build_definitions().resolve_job_def(parallel_ingest_job.name)
