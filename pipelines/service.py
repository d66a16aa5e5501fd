"""The one ingest service behind every front end (``bore ingest``, ``bore demo``, ``bore acquire
--ingest``, the Dagster assets and sensors).

A run goes validate -> process (with the run-quality checks of ``pipelines.checks`` after each checked
stage) -> store -> record in the catalog; a batch then refreshes the fleet datasets of the launchers
it touched (trends, forecasts, findings, wear-rate map, alerts against the maintenance limits) and
mirrors the alerts into the catalog. Front ends only parse arguments and print: the checks, verdicts,
reasons, catalog rows and store contents are the same whichever door a run came in by.

Dagster runs the same stages one asset at a time: :func:`begin` + :func:`validate` (``validated_run``),
``processing.register_run`` / ``grid_run`` / ``straightness_run`` / ``summarise_run``, with
:func:`apply_checks` after each checked stage, then :func:`store_run` (``stored_run``), and
:func:`refresh_fleet` / :func:`sync_alerts` (the fleet assets).

**A run_id is one run.** A run whose ``run_id`` is already stored under another launcher is refused
before it is processed, with a reason naming both launchers; ``allow_move=True`` (``bore ingest
--move``) moves it on purpose, and both launchers are refreshed.

**Refreshes** go launcher by launcher through ``pipelines.freshness``: one launcher's failure is a
one-line message in :attr:`BatchReport.refresh_failed` (exit code 1), never stops another's and
never touches the stored runs; a batch also redoes the refreshes that an earlier command left
unfinished (``freshness.needs_refresh``).
"""
from __future__ import annotations

import functools
import json
import shutil
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from analytics.errors import BoreError, StoreError
from analytics.limits import MaintenanceLimits
from analytics.plausibility import DEFAULT_BOUNDS
from sensors.raw import extract_raw_run, is_raw_run
from sensors.runformat import Run, peek_meta, peek_run_id, read_run
from storage.base import BoreStore
from storage.catalog import Catalog
from storage.ids import id_problem
from storage.tables import results_to_tables

from . import freshness, processing
from .checks import CheckResult, CheckThresholds, RunRefused, blocking_failure, refusal_reason, run_checks
from .config import PipelineConfig
from .fleet import alert_records, load_limits
from .freshness import FleetRefresh

__all__ = ["RunReport", "BatchReport", "FleetRefresh", "begin", "validate", "check_launcher", "apply_checks",
           "store_run", "fail", "ingest_run", "ingest_runs", "refresh_fleet", "refresh_stale", "sync_alerts",
           "all_launchers", "stored_launcher", "expand_run_dirs", "load_limits"]


@dataclass(frozen=True)
class RunReport:
    """What happened to one run."""

    source: Path
    run_id: str
    launcher_id: str | None
    shot_count: int | None
    status: str                       # "ingested" | "failed"
    reason: str | None                # why it failed: one line naming the file and field
    checks: tuple[CheckResult, ...]
    n_frames: int = 0
    n_skipped: int = 0
    rms_median_um: float = float("nan")
    store_path: Path | str | None = None  # a folder (folder store) or an s3:// URL
    warnings: tuple[str, ...] = ()
    seconds: float = 0.0
    traceback: str | None = None      # of an unexpected error (a bug), for BORE_DEBUG
    moved_from: str | None = None     # the launcher the run_id was stored under, when moved (allow_move)

    @property
    def ok(self) -> bool:
        return self.status == "ingested"


@dataclass(frozen=True)
class BatchReport:
    """What happened to a batch of runs, and to the launchers they touched."""

    runs: tuple[RunReport, ...]
    refreshed: dict            # launcher -> {trends, findings, alerts, open_alerts, epochs, ...}
    alerts_synced: dict        # counts of Catalog.sync_alerts
    limits_source: str | None
    refresh_failed: dict = field(default_factory=dict)  # launcher -> one-line message (FleetRefreshError)

    @property
    def n_ingested(self) -> int:
        return sum(r.ok for r in self.runs)

    @property
    def n_failed(self) -> int:
        return len(self.runs) - self.n_ingested

    @property
    def exit_code(self) -> int:
        return 1 if self.n_failed or self.refresh_failed else 0


# ---------------------------------------------------------------------------- stages
def begin(catalog: Catalog, source: Path, config: PipelineConfig, front_end: str) -> str:
    """A processing attempt of the run at ``source`` begins; returns its run id (``peek_run_id``).
    The attempt is held by this process, except a Dagster run's (its steps may run in processes of
    their own): that one by its lease, renewed by each stage's checks (storage/catalog.py)."""
    run_id = peek_run_id(source)
    owner = None if front_end == "dagster" else "this process"
    catalog.started(run_id, str(Path(source).absolute()), config.hash(), front_end, owner=owner)
    catalog.identify(run_id, *_identity(source))  # a run that fails stays under its launcher
    return run_id


def _identity(source: Path) -> tuple[str | None, int | None, str | None]:
    """(launcher_id, shot_count, campaign) as far as the run's run.json gives them (None each otherwise)."""
    doc = peek_meta(source)

    def typed(key, kind):
        v = doc.get(key)
        return v if isinstance(v, kind) and not isinstance(v, bool) else None
    shots, lid = typed("shot_count", int), typed("launcher_id", str)
    plausible = shots is not None and 0 <= shots <= DEFAULT_BOUNDS.max_shot_count  # as the door's bound
    return (lid if lid is not None and id_problem(lid) is None else None,
            shots if plausible else None, typed("campaign", str))


def stored_launcher(store: BoreStore, run_id: str) -> str | None:
    """The launcher ``run_id`` is stored under (the latest committed state), or None."""
    return store.stored_launcher(run_id)


def check_launcher(store: BoreStore, run: Run, allow_move: bool = False, source: Path | None = None) -> str | None:
    """Refuse a run whose run_id is stored under another launcher (StoreError naming both and the
    way to move it), unless ``allow_move``; returns that other launcher when the run is moved."""
    meta = run.meta
    old = stored_launcher(store, meta.run_id)
    if old is None or old == meta.launcher_id:
        return None
    if allow_move:
        return old
    raise StoreError(f"run {meta.run_id!r} is already stored under launcher {old!r} and this run is of launcher "
                     f"{meta.launcher_id!r}: refused (to move it to {meta.launcher_id!r} on purpose, ingest with "
                     f"--move)", file=str(Path(source or run.path) / "run.json"), field="launcher_id")


def validate(source: Path, config: PipelineConfig) -> Run:
    """Read and validate the run at ``source``; a raw trolley run (``bore-raw-run/1``) is first
    extracted into a temporary ``bore-run/1`` (removed once read)."""
    source = Path(source)
    if not is_raw_run(source):
        return read_run(source, min_points_per_frame=config.min_points_per_frame)
    tmp = Path(tempfile.mkdtemp(prefix="bore-extract-"))
    try:
        return read_run(extract_raw_run(source, tmp / "run"), min_points_per_frame=config.min_points_per_frame)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def apply_checks(catalog: Catalog, run_id: str, results: list[CheckResult]) -> CheckResult | None:
    """Record the verdicts in the catalog; on a blocking failure mark the run failed (the reason says
    which check and why) and return that check's result, else None."""
    catalog.record_checks(run_id, [r.as_dict() for r in results])
    bad = blocking_failure(results)
    if bad is not None:
        catalog.failed(run_id, refusal_reason(bad))
    return bad


def fail(catalog: Catalog, run_id: str, exc: BaseException) -> str:
    """Mark the run failed with the one-line reason of ``exc`` (and return it)."""
    if isinstance(exc, BoreError):
        reason = str(exc)
    elif isinstance(exc, Exception):
        reason = f"unexpected {type(exc).__name__}: {exc}"
    else:
        reason = f"interrupted ({type(exc).__name__})"
        catalog.interrupted(run_id, reason)
        return reason
    catalog.failed(run_id, reason)
    return reason


@functools.lru_cache(maxsize=1)
def _versions() -> dict:
    """The software versions a stored run records (looked up once per process: a batch asks per run)."""
    out = {}
    for pkg in ("bore-health", "numpy", "scipy", "numba", "pyarrow", "duckdb"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def _write(store: BoreStore, results: processing.RunResults, source: Path, allow_move: bool = False) -> Path | str:
    """One run's tables, effective config and copies of run.json and the profile, into the store."""
    run = results.run
    config_doc = {
        "config": results.config.as_dict(), "config_hash": results.config.hash(), "versions": dict(_versions()),
        "timings_s": results.timings_s, "warnings": list(results.warnings),
        "skipped_frames": [{"frame": s.frame, "reason": s.reason} for s in run.skipped],
    }
    files = {"config.json": (json.dumps(config_doc, indent=2) + "\n").encode(),
             "run.json": (json.dumps(run.meta.raw, indent=2) + "\n").encode(),
             "profile.json": (json.dumps(run.profile.to_dict(), indent=2) + "\n").encode()}
    tables = results_to_tables(results, str(source))
    # allow_move: the store branch's BoreStore.write_run(..., allow_move) enforces the rule at write time too
    return store.write_run(run.meta.run_id, run.meta.launcher_id, run.meta.shot_count, tables, files,
                           allow_move=allow_move)


def store_run(store: BoreStore, catalog: Catalog, results: processing.RunResults, source: Path,
              started: float, checks: Iterable[CheckResult] = (), allow_move: bool = False,
              moved_from: str | None = None) -> RunReport:
    """Write the run to the store (atomic, replacing an earlier version) and mark it ingested.
    ``started`` is the ``time.perf_counter()`` at which the attempt began; ``allow_move``: the run_id
    may be stored under another launcher (``moved_from``, :func:`check_launcher`), and moves."""
    source = Path(source).absolute()
    where = _write(store, results, source, allow_move)
    run, reg = results.run, results.registration
    rms = float(np.nanmedian(reg.rms_um)) if reg.registered.any() else float("nan")
    seconds = time.perf_counter() - started
    catalog.ingested(run.meta.run_id, launcher_id=run.meta.launcher_id, shot_count=run.meta.shot_count,
                     campaign=run.meta.raw.get("campaign"), n_frames=run.n_frames, n_frames_skipped=len(run.skipped),
                     rms_median_um=rms, store_path=str(where), timings_s=results.timings_s, config_hash=results.config.hash())
    return RunReport(source, run.meta.run_id, run.meta.launcher_id, run.meta.shot_count, "ingested", None,
                     tuple(checks), run.n_frames, len(run.skipped), rms, where, results.warnings, seconds,
                     moved_from=moved_from)


# ---------------------------------------------------------------------------- one run, a batch
def _failed(source: Path, run_id: str, reason: str, checks, seconds: float, tb: str | None = None) -> RunReport:
    doc = peek_meta(source)
    lid, shots = doc.get("launcher_id"), doc.get("shot_count")
    return RunReport(source, run_id, lid if isinstance(lid, str) else None,
                     shots if isinstance(shots, int) and not isinstance(shots, bool)
                     and 0 <= shots <= DEFAULT_BOUNDS.max_shot_count else None,
                     "failed", reason, tuple(checks), seconds=seconds, traceback=tb)


def ingest_run(source: str | Path, store: BoreStore, catalog: Catalog, config: PipelineConfig = PipelineConfig(),
               front_end: str = "cli", thresholds: CheckThresholds = CheckThresholds(),
               allow_move: bool = False) -> RunReport:
    """Validate, process, check, store and record one run. Never raises for a bad run or a bug: the
    report says ``failed`` with the reason (the catalog too: a run already stored stays
    ``ingested``, the failure is its latest attempt's), and the store is untouched. A run_id stored
    under another launcher is refused before processing unless ``allow_move``."""
    t0 = time.perf_counter()
    source = Path(source).absolute()
    run_id = begin(catalog, source, config, front_end)
    checks: list[CheckResult] = []

    def gate(stages, **outputs):
        results = [r for stage in stages for r in run_checks(stage, thresholds=thresholds, **outputs)]
        checks.extend(results)
        bad = apply_checks(catalog, run_id, results)
        if bad is not None:
            raise RunRefused(bad)

    try:
        run = validate(source, config)
        t_read = time.perf_counter() - t0
        moved_from = check_launcher(store, run, allow_move, source)
        gate(("validated_run",), run=run)
        results = processing.process_run(run, config, gate=gate)
        results.timings_s["read_s"] = t_read
        return store_run(store, catalog, results, source, t0, checks, allow_move, moved_from)
    except RunRefused as exc:  # already recorded by apply_checks
        return _failed(source, run_id, str(exc), checks, time.perf_counter() - t0)
    except Exception as exc:
        tb = None if isinstance(exc, BoreError) else traceback.format_exc()
        return _failed(source, run_id, fail(catalog, run_id, exc), checks, time.perf_counter() - t0, tb)
    except BaseException as exc:  # KeyboardInterrupt, SystemExit: recorded, then on its way
        fail(catalog, run_id, exc)
        raise


def refresh_fleet(store: BoreStore, launchers: Iterable[str], limits: MaintenanceLimits) -> FleetRefresh:
    """Recompute the fleet datasets of each launcher against ``limits`` (``freshness.refresh_one``:
    with its refresh state); a launcher that fails is in ``.failed`` with its one-line message and
    never stops the others."""
    return freshness.refresh_launchers(store, launchers, limits)


def refresh_stale(store: BoreStore) -> list[str]:
    """The launchers whose fleet datasets an earlier command left stale and that should be refreshed
    now (``freshness.needs_refresh``: not being refreshed by a live process, not failed on exactly
    the runs stored now)."""
    try:
        rows = freshness.fleet_status(store)
    except StoreError:  # unreadable right now: the next command redoes them
        return []
    return [r["launcher_id"] for r in rows if freshness.needs_refresh(r)]


def sync_alerts(store: BoreStore, catalog: Catalog, launchers: Iterable[str]) -> dict:
    """Mirror the store's alerts of ``launchers`` into the catalog (the limits file is the one engine)."""
    ids = list(launchers)
    return catalog.sync_alerts(alert_records(store), ids) if ids else {}


def all_launchers(store: BoreStore) -> list[str]:
    """Every launcher with a run or a refresh state in the store (one whose runs all moved away still
    has fleet rows to clear)."""
    return store.query("SELECT launcher_id FROM runs UNION SELECT launcher_id FROM fleet_state ORDER BY 1"
                       ).column(0).to_pylist()


Progress = Callable[[str, "RunReport | None", int, int], None]


def ingest_runs(paths: Iterable[str | Path], store: BoreStore, catalog: Catalog,
                config: PipelineConfig = PipelineConfig(), limits: MaintenanceLimits | None = None,
                progress: Progress | None = None, front_end: str = "cli", refresh: bool = True,
                thresholds: CheckThresholds = CheckThresholds(), allow_move: bool = False) -> BatchReport:
    """Ingest runs (a folder of runs is expanded), then refresh the launchers touched (and those a
    run was moved from, and those an earlier command left stale: :func:`refresh_stale`) and sync
    their alerts. ``allow_move``: a run_id stored under another launcher moves (else it is refused).
    ``progress(event, report, i, n)`` is called with ``"start"`` (report None) before and ``"done"``
    after each run, and ``"refresh"`` before the refresh."""
    dirs = expand_run_dirs(paths)
    reports = []
    for i, d in enumerate(dirs, 1):
        if progress is not None:
            progress("start", None, i, len(dirs))
        reports.append(ingest_run(d, store, catalog, config, front_end, thresholds, allow_move))
        if progress is not None:
            progress("done", reports[-1], i, len(dirs))
    touched = list(dict.fromkeys(lid for r in reports if r.ok for lid in (r.launcher_id, r.moved_from) if lid))
    done, synced, source = FleetRefresh(), {}, None
    if not refresh:
        return BatchReport(tuple(reports), done.refreshed, synced, source, done.failed)
    lim = None
    if touched:
        if progress is not None:
            progress("refresh", None, len(dirs), len(dirs))
        lim = limits if limits is not None else load_limits(store.root)
        done = refresh_fleet(store, touched, lim)
    # then the launchers an earlier command left stale (asked after the refresh: the same state of the
    # store as the alert sync's, so its query connection serves both)
    stale = [lid for lid in refresh_stale(store) if lid not in done.refreshed and lid not in done.failed]
    if stale:
        if progress is not None and not touched:
            progress("refresh", None, len(dirs), len(dirs))
        lim = lim or (limits if limits is not None else load_limits(store.root))
        more = refresh_fleet(store, stale, lim)
        done = FleetRefresh({**done.refreshed, **more.refreshed}, {**done.failed, **more.failed})
    if lim is not None:
        synced = sync_alerts(store, catalog, list(done.refreshed))
        source = lim.source
    return BatchReport(tuple(reports), done.refreshed, synced, source, done.failed)


def expand_run_dirs(paths: Iterable[str | Path]) -> list[Path]:
    """Run folders named directly, and the run folders inside a folder that is not a run itself."""
    out = []
    for p in map(Path, paths):
        if p.is_dir() and not (p / "run.json").exists() and not (p / "DONE").exists():
            subs = sorted(d for d in p.iterdir() if d.is_dir() and (d / "run.json").exists())
            out.extend(subs if subs else [p])
        else:
            out.append(p)
    return out
