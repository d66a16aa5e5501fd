"""``bore ingest``, ``bore refresh``, ``bore demo``: the service's ingest and fleet refresh
(``pipelines.service``) and the end-to-end demo (``pipelines.demo``)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from ._common import (LIMITS_HELP, STORE_HELP, ingest_batch, ints, load_limits, open_catalog, open_store,
                      require_writer)
from ._help import BoreCommand


def ingest(
    run_dirs: List[Path] = typer.Argument(..., metavar="RUN_DIR", help="Run folders (bore-run/1 or raw bore-raw-run/1), "
                                                                        "or folders containing runs."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    config: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, metavar="FILE",
                                          help="JSON file of settings overriding the defaults (keys: registration, "
                                                     "deviation, min_points_per_frame); default $BORE_CONFIG."),
    debug: bool = typer.Option(False, help="Show the traceback of unexpected errors (as BORE_DEBUG=1 does)."),
    limits: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, metavar="FILE", help=LIMITS_HELP),
    refresh: bool = typer.Option(True, "--refresh/--no-refresh",
                                 help="Recompute the touched launchers' trends and alerts afterwards (default); "
                                      "--no-refresh for a batch to be followed by one 'bore refresh'."),
    move: bool = typer.Option(False, "--move",
                              help="A run whose run_id is already stored under another launcher is moved to this "
                                   "run's launcher (replacing it there; both launchers are refreshed). Without it "
                                   "such a run is refused."),
):
    """Ingest runs into the store, then refresh the launchers they touched.

    Each run is validated, every profile registered, the deviation gridded, straightness and region
    summaries computed, the quality checks run and the results written to the store (re-ingesting
    a run replaces it); a path that does not exist stops the command before anything is created. A
    run that fails is one FAILED line and the others still ingest (exit code 1).
    Then the trends, forecasts, findings, wear-rate map and alerts of each launcher touched are
    recomputed (and any launcher an earlier command left stale); a launcher whose refresh fails is one
    line naming it (exit code 1) and the others are still refreshed."""
    report = ingest_batch(run_dirs, store, config, limits, front_end="cli", refresh=refresh, debug=debug,
                          allow_move=move)
    raise typer.Exit(report.exit_code)


def refresh(
    launcher: Optional[List[str]] = typer.Option(None, help="Launcher id (repeatable); default: every launcher."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    limits: Optional[Path] = typer.Option(None, exists=True, dir_okay=False, metavar="FILE", help=LIMITS_HELP),
):
    """Recompute trends, forecasts, findings, the wear-rate map and alerts, and mirror the alerts into
    the run catalog (after changing the limits, or to redo a refresh that did not finish). A launcher
    whose refresh fails is one line naming it (exit code 1); the others are still refreshed."""
    from pipelines import service

    from ._output import print_refresh

    require_writer("bore refresh")
    st = open_store(store, create=False)
    lim = load_limits(st, limits)
    ids = launcher or service.all_launchers(st)
    done = service.refresh_fleet(st, ids, lim)
    service.sync_alerts(st, open_catalog(st), list(done.refreshed))
    print_refresh(done.refreshed, done.failed, lim.source)
    raise typer.Exit(1 if done.failed else 0)


def demo(
    out: Path = typer.Option(Path("demo-output"), metavar="DIR", help="Folder for the simulated runs, the store and the report."),
    frames: int = typer.Option(833, min=10, help="Frames per run."),
    seed: int = typer.Option(0, help="Seed of the simulated launcher and noise."),
    shots: str = typer.Option("0,300,600", help="Shot counts of the inspections, comma-separated (a foreign body in the last)."),
    dagster: bool = typer.Option(True, "--dagster/--no-dagster",
                                 help="Ingest through the Dagster job in-process (default), or directly like 'bore ingest'."),
):
    """The main job end to end on simulated data, with the planner's report at the end.

    Simulates a launcher's inspections (a foreign body in the last) into OUT/runs, ingests them
    (through the Dagster inbox sensor and job, in-process, by default), prints the summaries, the
    catalog, the open alerts and where to look (absolute paths), and writes the maintenance
    planner's report."""
    from pipelines.demo import run_demo

    require_writer("bore demo")
    run_demo(out, frames, seed, dagster, shots=tuple(ints(shots, "--shots")), echo=typer.echo)


def register(app: typer.Typer) -> None:
    app.command(cls=BoreCommand)(ingest)
    app.command(cls=BoreCommand)(refresh)
    app.command(cls=BoreCommand)(demo)
