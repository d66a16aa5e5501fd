"""Ingest: read a run, process it, write it to the store. Used by ``bore ingest`` and Dagster."""
from __future__ import annotations

import json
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


def ingest_run(path: str | Path, store: Store, config: PipelineConfig = PipelineConfig()) -> IngestReport:
    """Read, validate, process and store one run. Raises BoreError subclasses on bad input; the
    store is only touched once everything has been computed."""
    t0 = time.perf_counter()
    from sensors.raw import is_raw_run

    if is_raw_run(path):  # a raw trolley run (bore-raw-run/1): extract it into a temporary bore-run/1 first
        return _ingest_raw(Path(path), store, config, t0)
    run = read_run(path, min_points_per_frame=config.min_points_per_frame)
    results = process_run(run, config)
    where = store_results(store, results, Path(path).absolute())
    import numpy as np

    rms = float(np.nanmedian(results.registration.rms_um)) if results.registration.registered.any() else float("nan")
    return IngestReport(run.meta.run_id, run.meta.launcher_id, run.meta.shot_count, run.n_frames,
                        len(run.skipped), rms, where, results.warnings, time.perf_counter() - t0)


def _ingest_raw(path: Path, store: Store, config: PipelineConfig, t0: float) -> IngestReport:
    import shutil
    import tempfile

    import numpy as np

    from sensors.raw import extract_raw_run

    tmp = Path(tempfile.mkdtemp(prefix="bore-extract-"))
    try:
        extracted = extract_raw_run(path, tmp / "run")
        run = read_run(extracted, min_points_per_frame=config.min_points_per_frame)
        results = process_run(run, config)
        where = store_results(store, results, path.absolute())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    reg = results.registration
    rms = float(np.nanmedian(reg.rms_um)) if reg.registered.any() else float("nan")
    return IngestReport(run.meta.run_id, run.meta.launcher_id, run.meta.shot_count, run.n_frames,
                        len(run.skipped), rms, where, results.warnings, time.perf_counter() - t0)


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
