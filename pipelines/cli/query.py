"""``bore query``, ``bore runs``, ``bore report``, ``bore repeatability``, ``bore attitude``: reading
the store and the catalog, and the method's attitude figures."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from ._common import STORE_HELP, floats, open_catalog, open_store, pick_launcher
from ._help import BoreCommand
from ._output import Fmt, fail, format_table, print_table, rows_table

RUN_COLUMNS = ["run_id", "launcher_id", "shot_count", "status", "reason", "last_attempt_status", "last_attempt_reason",
               "config_hash", "front_end", "attempts", "n_frames", "n_frames_skipped", "rms_median_um", "duration_s",
               "received_at", "finished_at", "last_attempt_started_at", "outcome"]
#: ``bore runs`` without ``--wide``: what fits 120 columns (the reason is cut to fit)
RUN_COLUMNS_NARROW = ["run_id", "launcher_id", "shot_count", "status", "last_attempt_status", "rms_median_um",
                      "finished_at", "reason"]
TABLE_WIDTH = 120


def query(
    sql: str = typer.Argument(..., metavar="SQL", help="One read-only DuckDB statement (SELECT, WITH, VALUES, TABLE, "
                                                       "FROM, DESCRIBE, SHOW, SUMMARIZE or EXPLAIN) over the views: "
                                                       "runs, poses, deviation, straightness, region_summary, "
                                                       "wear_trends, alerts, findings, events, wear_rate_map, "
                                                       "maintenance_plan, ...; "
                                                       "'-' reads it from stdin."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    format: Fmt = typer.Option(Fmt.table, "--format", help="Output format: table (numbers rounded to their unit's "
                                                           "precision), csv or json (full precision)."),
):
    """Run one read-only SQL statement over the store and print the result.

    It reads the last committed state without waiting for a writer; anything that would write a file,
    attach a database, load an extension, change a setting or read a file outside the store is
    refused (exit code 2). A query of a fleet view (wear_trends, alerts, findings, ...) while some
    launcher's fleet datasets are stale (a refresh that did not finish or failed, runs stored since)
    prints a warning line per such launcher on stderr."""
    from pipelines.freshness import stale_note

    if sql == "-":
        sql = sys.stdin.read()
        if not sql.strip():
            fail("SQL: '-' reads the query from stdin, and stdin was empty")
    st = open_store(store, create=False)
    print_table(st.rows(sql), format)  # rows of plain types are read without pyarrow (storage.sandbox.Rows)
    for line in stale_note(st, sql):
        typer.echo(line, err=True)


def runs(
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    launcher: Optional[str] = typer.Option(None, help="Only this launcher."),
    status: Optional[str] = typer.Option(None, help="Only runs in this state: received, processing, ingested, failed, "
                                                    "interrupted."),
    format: Fmt = typer.Option(Fmt.table, "--format", help="Output format (csv and json: every column)."),
    wide: bool = typer.Option(False, "--wide", help="Every column in the table (default: run, launcher, shots, status, "
                                                    "last attempt, rms, finished, and the reason cut to fit 120 "
                                                    "characters)."),
):
    """List the run catalog: every inspection run seen, with its state and reason.

    States are received, processing, ingested, failed (with the reason: refused by a check, refused
    as bad input, or failed) or interrupted (the ingest died); the last attempt's state and reason
    are shown beside it (a refused re-ingest of a stored run: status ingested, last attempt failed);
    a failed run is listed under its launcher whenever its run.json names one. --wide adds the
    outcome, config hash, front end, attempts, skipped frames and times. The catalog is
    $BORE_CATALOG_URL, else catalog.sqlite in the store."""
    import pyarrow as pa

    from storage.catalog import STATUSES

    if status and status not in STATUSES:
        fail(f"--status: expected one of {', '.join(STATUSES)}, got {status!r}")
    from pipelines.inspections import outcome

    rows = [dict(r, outcome=outcome(r)) for r in open_catalog(store, create=False).runs(launcher_id=launcher,
                                                                                          status=status)]
    cols = RUN_COLUMNS if wide or format is not Fmt.table else RUN_COLUMNS_NARROW
    table = pa.table({c: pa.array([r[c] for r in rows]) if rows else pa.array([], pa.string()) for c in cols})
    text = format_table(table, format, max_width=None if wide else TABLE_WIDTH, shrink="reason")
    sys.stdout.write(text)
    if format is Fmt.table and not wide and "...\n" in text:
        typer.echo("(reasons cut to fit 120 columns: --wide, or --format csv, shows them whole)")


def report(
    launcher: Optional[str] = typer.Option(None, help="Launcher id (default: the store's only launcher)."),
    out: Optional[Path] = typer.Option(None, metavar="FILE", help="HTML file to write (default: report-LAUNCHER.html)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
):
    """Write the maintenance planner's HTML report of a launcher.

    One self-contained file: when to act first (the maintenance plan), open alerts with where they
    are, the latest deviation map with crops, the worst frame's cross-section, the changes since the
    previous inspection, events, trends, straightness, hot spots and every inspection run. A launcher
    whose fleet datasets are stale is refreshed first; with reader credentials (BORE_READ_ONLY) it is
    not: the report is written from the last refresh, with a warning. Progress goes to stderr."""
    from pipelines.freshness import fleet_status, needs_refresh, refresh_launchers

    from ._common import load_limits, settings
    from ._output import Stages

    stages = Stages("report")
    stages("reading the store")
    st = open_store(store, create=False)
    launcher = pick_launcher(st, launcher)
    stale = any(needs_refresh(r) for r in fleet_status(st, [launcher]))
    if stale and settings().read_only:
        typer.echo(f"warning: launcher {launcher}'s trends, plan and alerts are stale (runs stored since their last "
                   "refresh); BORE_READ_ONLY is set, so they are not refreshed: the report shows the last refresh "
                   "(a writer's 'bore refresh', or the deployment's fleet job, updates them)", err=True)
    elif stale:  # refresh first (pipelines/freshness.py)
        stages("refreshing the launcher's trends (they were stale)")
        done = refresh_launchers(st, [launcher], load_limits(st, None))
        for message in done.failed.values():
            typer.echo(f"warning: {message}", err=True)
    from pipelines.report import write_report

    path = write_report(st, launcher, out or Path(f"report-{launcher}.html"), progress=stages,
                        catalog=open_catalog(st, create=False))
    typer.echo(f"report written: {path.absolute()}")


def repeatability(
    launcher: Optional[str] = typer.Option(None, help="Launcher id (default: the store's only launcher)."),
    shot_count: Optional[int] = typer.Option(None, help="Only this shot count (default: every shot count with repeats)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
):
    """Agreement between repeated inspections at the same shot count: ICC(2,1) with its 95 % interval.

    For straightness (side_um, arch_um) and the deviation grid (deviation_um)."""
    from pipelines.fleet import repeatability as icc

    st = open_store(store, create=False)
    launcher = pick_launcher(st, launcher)
    rows = icc(st, launcher, shot_count)
    if not rows:
        fail(f"launcher {launcher}: no shot count has two or more inspections to compare", code=1)
    cols = ["shot_count", "quantity", "n_runs", "n_targets", "icc", "ci_low", "ci_high"]
    print_table(rows_table([{c: r[c] for c in cols} for r in rows]))
    typer.echo(f"ICC: {rows[0]['icc_type']}, 95 % interval (F test, McGraw & Wong 1996)")


def attitude(
    lift_mm: str = typer.Option("0,3,5", help="Front-wheel lifts (mm), comma-separated."),
    wheelbase_mm: float = typer.Option(150.0, help="Trolley wheelbase (mm)."),
    y_r_mm: float = typer.Option(40.0, help="Height of the measured point above the pitch axis (mm)."),
    sensor_um: float = typer.Option(10.0, help="Ring-laser profile measurement error (um, 1 sigma)."),
    registration_um: float = typer.Option(7.5, help="Registration (pose) error (um; 7.5 is the measured p99 on simulated runs)."),
    spot_um: float = typer.Option(3.0, help="Dot-laser spot centre error (um)."),
):
    """What a wheel lift costs: the attitude deviation and the test accuracy it leaves.

    Attitude deviation by eq. 14-15 (the method's Table 1); test accuracy by eq. 29, the
    root-sum-square of the sensor, registration, spot and attitude errors: what a rough bore (a
    wheel riding over a bump of LIFT mm) costs."""
    import numpy as np

    from analytics.attitude import attitude_deviation_um, pitch_rad, test_accuracy_um

    lifts = np.array(floats(lift_mm, "--lift-mm"))
    try:
        pitch = pitch_rad(lifts, wheelbase_mm)
        dev = attitude_deviation_um(lifts, wheelbase_mm, y_r_mm)
        total = test_accuracy_um(sensor_um, registration_um, spot_um, dev)
        smooth = float(test_accuracy_um(sensor_um, registration_um, spot_um))
    except ValueError as exc:
        fail(f"--lift-mm/--wheelbase-mm/--sensor-um/--registration-um/--spot-um: {exc}")
    print_table(rows_table([{"lift_mm": float(lift), "pitch_rad": float(p), "deviation_um": round(float(d), 2),
                             "test_accuracy_um": round(float(t), 2), "cost_of_roughness_um": round(float(t) - smooth, 2)}
                            for lift, p, d, t in zip(lifts, pitch, dev, total)]))
    typer.echo(f"test accuracy (eq. 29) = sqrt(sensor^2 + registration^2 + spot^2 + attitude^2); "
               f"on a smooth bore {smooth:.2f} um")


def register(app: typer.Typer) -> None:
    for command in (query, runs, report, repeatability, attitude):
        app.command(cls=BoreCommand)(command)
