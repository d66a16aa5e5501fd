"""``bore query``, ``bore runs``, ``bore report``, ``bore repeatability``, ``bore attitude``: reading
the store and the catalog, and the method's attitude figures."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._common import STORE_HELP, floats, open_catalog, open_store
from ._output import Fmt, fail, print_table, rows_table

RUN_COLUMNS = ["run_id", "launcher_id", "shot_count", "status", "reason", "config_hash", "front_end", "attempts",
               "n_frames", "n_frames_skipped", "rms_median_um", "duration_s", "received_at", "finished_at"]


def query(
    sql: str = typer.Argument(..., help="One read-only DuckDB statement (SELECT, WITH, VALUES, TABLE, FROM, "
                                        "DESCRIBE, SHOW, SUMMARIZE or EXPLAIN) over the views: runs, poses, "
                                        "deviation, straightness, region_summary, wear_trends, alerts, findings, "
                                        "wear_rate_map."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    format: Fmt = typer.Option(Fmt.table, "--format", help="Output format."),
):
    """Run one read-only SQL statement over the store and print the result. It reads the last committed
    state without waiting for a writer; anything that would write a file, attach a database, load an
    extension, change a setting or read a file outside the store is refused (exit code 2)."""
    print_table(open_store(store).query(sql), format)


def runs(
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    launcher: Optional[str] = typer.Option(None, help="Only this launcher."),
    status: Optional[str] = typer.Option(None, help="Only runs in this state: received, processing, ingested, failed."),
    format: Fmt = typer.Option(Fmt.table, "--format", help="Output format."),
):
    """List the run catalog: every inspection run seen, its state (received, processing, ingested or
    failed with the reason), config hash and timings. The catalog is $BORE_CATALOG_URL, else
    catalog.sqlite in the store."""
    import pyarrow as pa

    from storage.catalog import STATUSES

    if status and status not in STATUSES:
        fail(f"--status: expected one of {', '.join(STATUSES)}, got {status!r}")
    rows = open_catalog(store).runs(launcher_id=launcher, status=status)
    print_table(pa.table({c: pa.array([r[c] for r in rows]) if rows else pa.array([], pa.string())
                          for c in RUN_COLUMNS}), format)


def report(
    launcher: str = typer.Option(..., help="Launcher id."),
    out: Optional[Path] = typer.Option(None, help="HTML file to write (default: report-LAUNCHER.html)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
):
    """Write one self-contained HTML report for a maintenance planner: open alerts first, findings since
    the last inspection, runs, the latest deviation map, straightness, trends with limits and forecasts."""
    from pipelines.report import write_report

    path = write_report(open_store(store), launcher, out or Path(f"report-{launcher}.html"))
    typer.echo(f"report written: {path.absolute()}")


def repeatability(
    launcher: str = typer.Option(..., help="Launcher id."),
    shot_count: Optional[int] = typer.Option(None, help="Only this shot count (default: every shot count with repeats)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
):
    """Intraclass correlation ICC(2,1) with its 95 % interval between repeated inspections at the same
    shot count, for straightness (side_um, arch_um) and the deviation grid (deviation_um)."""
    from pipelines.fleet import repeatability as icc

    rows = icc(open_store(store), launcher, shot_count)
    if not rows:
        fail(f"launcher {launcher}: no shot count has two or more inspections to compare", code=1)
    cols = ["shot_count", "quantity", "n_runs", "n_targets", "icc", "ci_low", "ci_high"]
    print_table(rows_table([{c: round(r[c], 4) if isinstance(r[c], float) else r[c] for c in cols} for r in rows]))
    typer.echo(f"ICC: {rows[0]['icc_type']}, 95 % interval (F test, McGraw & Wong 1996)")


def attitude(
    lift_mm: str = typer.Option("0,3,5", help="Front-wheel lifts (mm), comma-separated."),
    wheelbase_mm: float = typer.Option(150.0, help="Trolley wheelbase (mm)."),
    y_r_mm: float = typer.Option(40.0, help="Height of the measured point above the pitch axis (mm)."),
    sensor_um: float = typer.Option(10.0, help="Ring-laser profile measurement error (um, 1 sigma)."),
    registration_um: float = typer.Option(7.5, help="Registration (pose) error (um; 7.5 is the measured p99 on simulated runs)."),
    spot_um: float = typer.Option(3.0, help="Dot-laser spot centre error (um)."),
):
    """Attitude deviation caused by a wheel lift (eq. 14-15; the method's Table 1) and the test accuracy
    it leaves (eq. 29: root-sum-square of the sensor, registration, spot and attitude errors), so you can
    see what a rough bore (a wheel riding over a bump of LIFT mm) costs."""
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
        app.command()(command)
