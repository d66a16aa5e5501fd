"""``bore``: the command line of the bore health-monitoring service.

Heavy libraries are imported inside the commands, so ``bore --help`` is instant.
"""
from __future__ import annotations

import sys
from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

app = typer.Typer(
    name="bore", no_args_is_help=True, add_completion=False, rich_markup_mode=None,
    pretty_exceptions_enable=False,
    help=("Bore health monitoring for electromagnetic launchers.\n\n"
          "Typical use: 'bore simulate runs/' (or take real trolley runs), 'bore ingest runs/', "
          "then 'bore query \"SELECT * FROM region_summary\"'. The store is $BORE_STORE or ./bore-store."),
)

STORE_HELP = "Store folder (default: $BORE_STORE or ./bore-store)."


class Fmt(str, Enum):
    table = "table"
    csv = "csv"
    json = "json"


def _fail(message: str, code: int = 2) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def _store(path: Optional[Path]):
    from analytics.errors import BoreError
    from storage.store import open_store

    try:
        return open_store(path)  # a folder, or s3://bucket/prefix ($BORE_STORE when not given)
    except BoreError as exc:
        _fail(str(exc))


def _catalog(store_root: Path):
    """The run catalog ($BORE_CATALOG_URL, else SQLite in the store)."""
    from analytics.errors import BoreError
    from storage.catalog import Catalog

    try:
        return Catalog(store_root=store_root)
    except BoreError as exc:
        _fail(str(exc))


def _ints(text: str, option: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        _fail(f"{option}: expected comma-separated whole numbers such as 0,300,600, got {text!r}")
    if not values or min(values) < 0:
        _fail(f"{option}: expected non-negative whole numbers, got {text!r}")
    return values


@app.command()
def simulate(
    out: Path = typer.Argument(..., help="Folder to write the runs into (one sub-folder per run)."),
    launcher: str = typer.Option("L01", help="Launcher id."),
    shots: str = typer.Option("0,300,600", help="Shot counts to inspect at, comma-separated."),
    repeats: int = typer.Option(1, min=1, max=26, help="Inspections per shot count (run ids ...-a, -b, ...)."),
    frames: int = typer.Option(800, min=2, help="Frames per run."),
    points: int = typer.Option(2000, min=60, help="Profile points per frame."),
    profile: Optional[Path] = typer.Option(None, help="Design profile (bore-profile/1 JSON); default: the concave R60 example."),
    seed: int = typer.Option(0, help="Seed of the launcher's features and of the noise."),
    foreign_body: bool = typer.Option(False, "--foreign-body", help="Put a 5 mm foreign body on the left insulator."),
    point_noise_um: float = typer.Option(10.0, help="Point noise (um, along the laser ray)."),
):
    """Simulate inspection runs of a launcher whose bore wears with shot count (with ground truth)."""
    import numpy as np

    from analytics.errors import BoreError
    from sensors.runformat import default_profile_path, load_profile
    from sensors.simulator import LauncherModel, ScanConfig, default_foreign_body, run_id_for, save_run, simulate_run

    shot_list = _ints(shots, "--shots")
    try:
        prof = load_profile(profile or default_profile_path())
    except BoreError as exc:
        _fail(str(exc))
    model = LauncherModel.build(launcher, prof, seed=seed)
    scan = ScanConfig(n_frames=frames, points_per_frame=points, point_noise_um=point_noise_um)
    fb = default_foreign_body(model, scan) if foreign_body else None
    for i, sh in enumerate(shot_list):
        for r in range(repeats):
            rng = np.random.default_rng([seed, sh, r, i])
            sim = simulate_run(model, sh, rng, scan, repeat=r, foreign_body=fb)
            path = save_run(sim, out / run_id_for(launcher, sh, r))
            typer.echo(f"wrote {path}  ({frames} frames, {sim.points['frame'].size} points, {sh} shots)")


@app.command()
def ingest(
    run_dirs: List[Path] = typer.Argument(..., help="Run folders (bore-run/1), or folders containing runs."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    config: Optional[Path] = typer.Option(None, help="JSON file of settings overriding the defaults "
                                                     "(keys: registration, deviation, min_points_per_frame)."),
    debug: bool = typer.Option(False, help="Show the traceback of unexpected errors."),
):
    """Ingest runs: validate, register every profile, grid the deviation, compute straightness and
    region summaries, and write them to the store (re-ingesting a run replaces it)."""
    import json

    from analytics.errors import BoreError
    from pipelines.ingest import expand_run_dirs, ingest_run
    from pipelines.processing import PipelineConfig

    cfg = PipelineConfig()
    if config:
        try:
            cfg = PipelineConfig.from_dict(json.loads(config.read_text()))
        except (OSError, json.JSONDecodeError) as exc:
            _fail(f"{config}: cannot read the settings: {exc}")
        except BoreError as exc:
            _fail(f"{config}: {exc}")
    st = _store(store)
    cat = _catalog(st.root)
    dirs = expand_run_dirs(run_dirs)
    failed = 0
    for i, d in enumerate(dirs, 1):
        prefix = f"[{i}/{len(dirs)}]"
        try:
            rep = ingest_run(d, st, cfg, catalog=cat, front_end="cli")
        except BoreError as exc:
            failed += 1
            typer.echo(f"{prefix} FAILED {d}: {exc}", err=True)
            continue
        except Exception as exc:  # a bug or an environment problem: still one line, and go on
            failed += 1
            typer.echo(f"{prefix} FAILED {d}: unexpected {type(exc).__name__}: {exc}", err=True)
            if debug:
                import traceback

                traceback.print_exc()
            continue
        skipped = f", {rep.n_skipped} frame(s) skipped" if rep.n_skipped else ""
        typer.echo(f"{prefix} ingested {rep.run_id} (launcher {rep.launcher_id}, {rep.shot_count} shots): "
                   f"{rep.n_frames} frames{skipped}, median rms_um {rep.rms_median_um:.2f}, {rep.seconds:.1f} s")
        for w in rep.warnings:
            typer.echo(f"{prefix}   warning: {w}")
    typer.echo(f"{len(dirs) - failed} ingested, {failed} failed; store {st.root}")
    if failed:
        raise typer.Exit(1)


def print_table(table, fmt: Fmt = Fmt.table, out=None) -> None:
    """Print an Arrow table as an aligned table, CSV with a header, or JSON records."""
    import csv
    import json
    import math

    out = out or sys.stdout
    rows = table.to_pylist()
    cols = table.column_names
    if fmt is Fmt.csv:
        w = csv.writer(out, lineterminator="\n")
        w.writerow(cols)
        for r in rows:
            w.writerow(["" if r[c] is None else r[c] for c in cols])
    elif fmt is Fmt.json:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v.isoformat() if hasattr(v, "isoformat") else v
        json.dump([{c: clean(r[c]) for c in cols} for r in rows], out, indent=1)
        out.write("\n")
    else:
        cells = [[_fmt(r[c]) for c in cols] for r in rows]
        numeric = [all(isinstance(r[c], (int, float)) or r[c] is None for r in rows) and rows for c in cols]
        widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(cols)]

        def line(values):
            return "  ".join(v.rjust(w) if num else v.ljust(w)
                             for v, w, num in zip(values, widths, numeric)).rstrip()
        out.write(line(cols) + "\n")
        out.write("  ".join("-" * w for w in widths) + "\n")
        for row in cells:
            out.write(line(row) + "\n")
        out.write(f"({len(rows)} row{'s' if len(rows) != 1 else ''})\n")


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        if v != v:
            return "NaN"
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e9):
            return f"{v:.4g}"
        text = f"{v:.4f}".rstrip("0")
        return text + "0" if text.endswith(".") else text
    return str(v)


@app.command()
def query(
    sql: str = typer.Argument(..., help="DuckDB SQL over the views: runs, poses, deviation, straightness, "
                                        "region_summary, wear_trends, alerts."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    format: Fmt = typer.Option(Fmt.table, "--format", help="Output format."),
):
    """Run SQL over the store and print the result."""
    from analytics.errors import BoreError

    st = _store(store)
    try:
        result = st.query(sql)
    except BoreError as exc:
        _fail(str(exc))
    print_table(result, format)


@app.command()
def attitude(
    lift_mm: str = typer.Option("0,3,5", help="Front-wheel lifts (mm), comma-separated."),
    wheelbase_mm: float = typer.Option(150.0, help="Trolley wheelbase (mm)."),
    y_r_mm: float = typer.Option(40.0, help="Height of the measured point above the pitch axis (mm)."),
):
    """Attitude deviation caused by a wheel lift (eq. 14-15; the method's Table 1)."""
    import numpy as np
    import pyarrow as pa

    from analytics.attitude import attitude_deviation_um, pitch_rad

    try:
        lifts = np.array([float(v) for v in lift_mm.split(",")])
        dev = attitude_deviation_um(lifts, wheelbase_mm, y_r_mm)
        pitch = pitch_rad(lifts, wheelbase_mm)
    except ValueError as exc:
        _fail(f"--lift-mm: {exc}")
    print_table(pa.table({"lift_mm": lifts, "pitch_rad": pitch, "deviation_um": np.round(dev, 2)}))


@app.command()
def demo(
    out: Path = typer.Option(Path("demo-output"), help="Folder for the simulated runs and the store."),
    frames: int = typer.Option(833, min=10, help="Frames per run."),
    seed: int = typer.Option(0, help="Seed of the simulated launcher and noise."),
    dagster: bool = typer.Option(True, "--dagster/--no-dagster",
                                 help="Ingest through the Dagster job in-process (default), or directly like 'bore ingest'."),
):
    """The main job end to end on the embedded default: simulate a launcher's inspections at
    0, 300 and 600 shots (a foreign body in the last) into an inbox, ingest them (through the Dagster
    inbox sensor and job, in-process, by default), and print the summaries and where to look."""
    import shutil

    import numpy as np

    from pipelines.ingest import ingest_run
    from sensors.runformat import default_profile_path, load_profile
    from sensors.simulator import LauncherModel, ScanConfig, default_foreign_body, run_id_for, save_run, simulate_run
    from storage.store import Store

    runs_dir = out / "runs"
    store_dir = out / "store"
    home = out / "dagster_home"
    shutil.rmtree(runs_dir, ignore_errors=True)
    prof = load_profile(default_profile_path())
    model = LauncherModel.build("L01", prof, seed=seed)
    scan = ScanConfig(n_frames=frames)
    shot_list = [0, 300, 600]
    typer.echo(f"1/3 simulating {len(shot_list)} inspections of launcher L01 ({frames} frames each) into {runs_dir}")
    paths = []
    for sh in shot_list:
        fb = default_foreign_body(model, scan) if sh == shot_list[-1] else None
        sim = simulate_run(model, sh, np.random.default_rng([seed, sh]), scan, foreign_body=fb)
        paths.append(save_run(sim, runs_dir / run_id_for("L01", sh)))
    st = Store(store_dir)
    if dagster:
        from pipelines.dagster_demo import run_inbox_in_process

        typer.echo(f"2/3 Dagster, in-process: inbox sensor -> ingest_run_job per run -> fleet_job "
                   f"(instance {home.absolute()}, store {st.root})")
        for line in run_inbox_in_process(runs_dir, st.root, home):
            typer.echo(f"    {line}")
    else:
        cat = _catalog(st.root)
        typer.echo(f"2/3 ingesting into {st.root}")
        for p in paths:
            rep = ingest_run(p, st, catalog=cat, front_end="demo")
            typer.echo(f"    {rep.run_id}: {rep.n_frames} frames, median rms_um {rep.rms_median_um:.2f}, {rep.seconds:.1f} s")
    typer.echo("3/3 summaries\n")
    typer.echo("Region summary per run (deviation, um; + is wear, - is deposit or foreign body):")
    print_table(st.query("SELECT run_id, shot_count, region, round(mean_um, 1) AS mean_um, round(p01_um, 1) AS p01_um, "
                         "round(p99_um, 1) AS p99_um, round(min_um, 1) AS min_um, round(max_um, 1) AS max_um "
                         "FROM region_summary ORDER BY shot_count, region"))
    typer.echo("Wear trends (least-squares rate over the runs):")
    print_table(st.query("SELECT launcher_id, region, metric, round(rate_um_per_shot, 4) AS rate_um_per_shot, n_runs "
                         "FROM wear_trends WHERE metric IN ('mean_um', 'p99_um', 'min_um') ORDER BY region, metric"))
    typer.echo("Straightness (max |deviation| from the chord, um):")
    print_table(st.query("SELECT run_id, round(max(abs(side_um)), 1) AS max_side_um, round(max(abs(arch_um)), 1) AS max_arch_um "
                         "FROM straightness GROUP BY run_id ORDER BY run_id"))
    typer.echo("Run catalog:")
    rows = _catalog(st.root).runs()
    import pyarrow as pa

    print_table(pa.table({c: [r[c] for r in rows] for c in ("run_id", "status", "reason", "front_end", "duration_s")}))
    typer.echo("Where to look:")
    typer.echo(f"  .venv/bin/bore query --store {st.root} \"SELECT * FROM runs\"")
    typer.echo(f"  .venv/bin/bore runs --store {st.root}")
    if dagster:
        typer.echo(f"  DAGSTER_HOME={home.absolute()} BORE_STORE={st.root} BORE_INBOX={runs_dir.absolute()} "
                   f".venv/bin/dagster dev -m pipelines.definitions -h 127.0.0.1   (lineage, checks, metadata)")


@app.command()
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
        _fail(f"--status: expected one of {', '.join(STATUSES)}, got {status!r}")
    from storage.store import default_store

    root = (store or default_store()).absolute()
    rows = _catalog(root).runs(launcher_id=launcher, status=status)
    cols = ["run_id", "launcher_id", "shot_count", "status", "reason", "config_hash", "front_end", "attempts",
            "n_frames", "n_frames_skipped", "rms_median_um", "duration_s", "received_at", "finished_at"]
    table = pa.table({c: pa.array([r[c] for r in rows]) if rows else pa.array([], pa.string()) for c in cols})
    print_table(table, format)


bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks that measure the service's figures and print a table.")
app.add_typer(bench_app, name="bench")


@bench_app.command("accuracy")
def bench_accuracy(
    seeds: int = typer.Option(3, min=1, help="Simulated launchers (seeds 0..N-1)."),
    shots: str = typer.Option("0,600", help="Shot counts, comma-separated."),
    frames: int = typer.Option(800, min=20, help="Frames per run."),
):
    """Registration, deviation and straightness accuracy against the simulator's truth, under the
    foundation issue's conditions (2,000 points, 10 um noise, 0.8 % outliers, 7 deg occlusion,
    4 deg roll, 2 mm offset, a 5 mm foreign body), with the limits the tests assert."""
    from dataclasses import asdict

    import pyarrow as pa

    from pipelines.bench import LIMITS, accuracy_row

    rows = []
    for seed in range(seeds):
        for sh in _ints(shots, "--shots"):
            rows.append(asdict(accuracy_row(seed, sh, frames)))
            typer.echo(f"  seed {seed}, {sh} shots: done", err=True)
    cols = {k: [r[k] for r in rows] for k in rows[0]}
    table = pa.table(cols)
    print_table(table)
    worst = {k: (min if LIMITS[k].startswith(">") else max)(cols[k]) for k in LIMITS}
    print_table(pa.table({"figure": list(LIMITS), "worst": [round(worst[k], 3) for k in LIMITS],
                          "limit": list(LIMITS.values())}))


@bench_app.command("fleet")
def bench_fleet(
    store: Optional[Path] = typer.Option(None, help="Store folder to synthesise into (default: a temporary "
                                                    "folder, deleted after). An existing fleet there is reused."),
    scale: float = typer.Option(1.0, min=1e-6, help="Fleet size relative to 20 launchers x 25 inspections x 833 "
                                                    "frames x ~250 bins (~100 M cells); 0.01 for a quick look."),
    repeat: int = typer.Option(3, min=1, help="Times each query runs (best and worst are shown)."),
):
    """Synthesise a fleet-size store at the grid level (the real schemas and layout) and time the
    queries users run: a launcher's trend, the worst locations across the fleet, one run's map.
    Prints the timings against their limits and the storage per inspection."""
    from pipelines.fleetbench import run_fleet_bench

    run_fleet_bench(store, scale, repeat, echo=typer.echo, print_table=print_table)


def main() -> None:
    """Entry point: BoreErrors and unexpected errors end as one line on stderr, never a traceback
    (set BORE_DEBUG=1 to see it)."""
    import os

    from analytics.errors import BoreError

    try:
        app(standalone_mode=True)
    except BoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except Exception as exc:
        if os.environ.get("BORE_DEBUG"):
            raise
        typer.echo(f"error: unexpected {type(exc).__name__}: {exc} (set BORE_DEBUG=1 for the traceback)", err=True)
        sys.exit(3)


if __name__ == "__main__":
    main()
