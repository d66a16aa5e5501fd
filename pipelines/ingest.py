"""Ingest: read a run, process it, write it to the store. Used by ``bore ingest`` and Dagster."""
from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from sensors.runformat import read_run
from storage.store import Store
from storage.tables import results_to_tables

from .processing import PipelineConfig, RunResults, process_run


@dataclass(frozen=True)
class IngestReport:
    run_id: str
    launcher_id: str
    shot_count: int
    n_frames: int
    n_skipped: int
    rms_median_um: float
    store_path: Path
    warnings: tuple[str, ...]
    seconds: float


def _versions() -> dict:
    out = {}
    for pkg in ("bore-health", "numpy", "scipy", "numba", "pyarrow", "duckdb"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def store_results(store: Store, results: RunResults, source: Path) -> Path:
    """Write one run's results (tables, effective config, copies of run.json and the profile)."""
    run = results.run
    tables = results_to_tables(results, str(source))
    config_doc = {
        "config": results.config.as_dict(), "config_hash": results.config.hash(), "versions": _versions(),
        "timings_s": results.timings_s, "warnings": list(results.warnings),
        "skipped_frames": [{"frame": s.frame, "reason": s.reason} for s in run.skipped],
    }
    files = {"config.json": (json.dumps(config_doc, indent=2) + "\n").encode(),
             "run.json": (json.dumps(run.meta.raw, indent=2) + "\n").encode(),
             "profile.json": (json.dumps(run.profile.to_dict(), indent=2) + "\n").encode()}
    return store.write_run(run.meta.run_id, run.meta.launcher_id, run.meta.shot_count, tables, files)


def report_for(results: RunResults, where: Path, seconds: float) -> IngestReport:
    import numpy as np

    run, reg = results.run, results.registration
    rms = float(np.nanmedian(reg.rms_um)) if reg.registered.any() else float("nan")
    return IngestReport(run.meta.run_id, run.meta.launcher_id, run.meta.shot_count, run.n_frames,
                        len(run.skipped), rms, where, results.warnings, seconds)


def record_ingested(catalog, rep: IngestReport, results: RunResults) -> None:
    """The catalog row of a run that is now in the store."""
    catalog.ingested(rep.run_id, launcher_id=rep.launcher_id, shot_count=rep.shot_count,
                     campaign=results.run.meta.raw.get("campaign"), n_frames=rep.n_frames,
                     n_frames_skipped=rep.n_skipped, rms_median_um=rep.rms_median_um, store_path=str(rep.store_path),
                     timings_s=results.timings_s, config_hash=results.config.hash())


def catalog_run_id(path: str | Path) -> str:
    """The run's id for the catalog: ``run_id`` of its run.json, else the folder name."""
    try:
        doc = json.loads((Path(path) / "run.json").read_text())
        if isinstance(doc, dict) and isinstance(doc.get("run_id"), str) and doc["run_id"]:
            return doc["run_id"]
    except (OSError, ValueError):
        pass
    return Path(path).name


def ingest_run(path: str | Path, store: Store, config: PipelineConfig = PipelineConfig(),
               catalog=None, front_end: str = "cli", refresh: bool = True, limits=None) -> IngestReport:
    """Read, validate, process and store one run. Raises BoreError subclasses on bad input; the
    store is only touched once everything has been computed. With a ``catalog``
    (``storage.catalog.Catalog``) the attempt is recorded: processing, then ingested or failed with
    the reason. With ``refresh`` the launcher's fleet datasets (trends, alerts, findings, wear-rate
    map; pipelines/fleet.py) are recomputed after; callers ingesting a batch pass False and call
    ``refresh_launcher`` once per launcher."""
    t0 = time.perf_counter()
    if catalog is not None:
        run_id = catalog_run_id(path)
        catalog.started(run_id, str(Path(path).absolute()), config.hash(), front_end)
    tmp = None
    try:
        source = Path(path)
        from sensors.raw import is_raw_run

        if is_raw_run(source):  # a raw trolley run (bore-raw-run/1): extract it into a temporary bore-run/1
            from sensors.raw import extract_raw_run

            tmp = Path(tempfile.mkdtemp(prefix="bore-extract-"))
            source = extract_raw_run(Path(path), tmp / "run")
        run = read_run(source, min_points_per_frame=config.min_points_per_frame)
        t_read = time.perf_counter() - t0
        results = process_run(run, config)
        results.timings_s["read_s"] = t_read
        where = store_results(store, results, Path(path).absolute())
    except BaseException as exc:
        if catalog is not None:
            reason = str(exc) if isinstance(exc, Exception) else type(exc).__name__
            catalog.failed(run_id, reason if reason else type(exc).__name__)
        raise
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    rep = report_for(results, where, time.perf_counter() - t0)
    if catalog is not None:
        record_ingested(catalog, rep, results)
    if refresh:
        from .fleet import refresh_launcher

        refresh_launcher(store, run.meta.launcher_id, limits)
    return rep


def expand_run_dirs(paths: list[Path]) -> list[Path]:
    """Run folders named directly, and the run folders inside a folder that is not a run itself."""
    out = []
    for p in paths:
        p = Path(p)
        if p.is_dir() and not (p / "run.json").exists() and not (p / "DONE").exists():
            subs = sorted(d for d in p.iterdir() if d.is_dir() and (d / "run.json").exists())
            out.extend(subs if subs else [p])
        else:
            out.append(p)
    return out
