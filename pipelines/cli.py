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
    limits: Optional[Path] = typer.Option(None, help="Limits file (TOML) for the alerts; default STORE/limits.toml, "
                                                     "else the packaged example limits."),
    refresh: bool = typer.Option(True, "--refresh/--no-refresh",
                                 help="Recompute the touched launchers' trends and alerts afterwards (default); "
                                      "--no-refresh for a batch to be followed by one 'bore refresh'."),
):
    """Ingest runs: validate, register every profile, grid the deviation, compute straightness and
    region summaries, and write them to the store (re-ingesting a run replaces it). Then the
    trends, forecasts, findings, wear-rate map and alerts of each launcher touched are recomputed."""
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
    lim = _limits(st, limits)
    cat = _catalog(st.root)
    dirs = expand_run_dirs(run_dirs)
    failed = 0
    touched: list[str] = []
    for i, d in enumerate(dirs, 1):
        prefix = f"[{i}/{len(dirs)}]"
        try:
            rep = ingest_run(d, st, cfg, catalog=cat, front_end="cli", refresh=False)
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
        if rep.launcher_id not in touched:
            touched.append(rep.launcher_id)
    if refresh:
        _refresh(st, touched, lim)
    if refresh and touched:
        from pipelines.fleet import alert_records

        cat.sync_alerts(alert_records(st), touched)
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
                                        "region_summary, wear_trends, alerts, findings, wear_rate_map."),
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
    sensor_um: float = typer.Option(10.0, help="Ring-laser profile measurement error (um, 1 sigma)."),
    registration_um: float = typer.Option(7.5, help="Registration (pose) error (um; 7.5 is the measured p99 on simulated runs)."),
    spot_um: float = typer.Option(3.0, help="Dot-laser spot centre error (um)."),
):
    """Attitude deviation caused by a wheel lift (eq. 14-15; the method's Table 1) and the test accuracy
    it leaves (eq. 29: root-sum-square of the sensor, registration, spot and attitude errors), so you can
    see what a rough bore (a wheel riding over a bump of LIFT mm) costs."""
    import numpy as np
    import pyarrow as pa

    from analytics.attitude import attitude_deviation_um, pitch_rad, test_accuracy_um

    try:
        lifts = np.array([float(v) for v in lift_mm.split(",")])
        dev = attitude_deviation_um(lifts, wheelbase_mm, y_r_mm)
        pitch = pitch_rad(lifts, wheelbase_mm)
    except ValueError as exc:
        _fail(f"--lift-mm: {exc}")
    try:
        total = test_accuracy_um(sensor_um, registration_um, spot_um, dev)
        smooth = test_accuracy_um(sensor_um, registration_um, spot_um)
    except ValueError as exc:
        _fail(f"--sensor-um/--registration-um/--spot-um: {exc}")
    print_table(pa.table({"lift_mm": lifts, "pitch_rad": pitch, "deviation_um": np.round(dev, 2),
                          "test_accuracy_um": np.round(total, 2),
                          "cost_of_roughness_um": np.round(total - smooth, 2)}))
    typer.echo(f"test accuracy (eq. 29) = sqrt(sensor^2 + registration^2 + spot^2 + attitude^2); "
               f"on a smooth bore {float(smooth):.2f} um")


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
    typer.echo("Wear trends (Theil-Sen rate over the runs; forecasts and intervals in the wear_trends view and the report):")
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

    # the planner's view (issue 5): open alerts, then the report
    typer.echo("Open alerts (limits: the packaged EXAMPLE values):")
    print_table(st.query("SELECT level, region, metric, round(value, 1) AS value, threshold, message FROM alerts "
                         "WHERE status = 'open' ORDER BY CASE level WHEN 'limit' THEN 0 WHEN 'warning' THEN 1 ELSE 2 END"))
    from pipelines.report import write_report

    report_path = write_report(st, "L01", out / "report-L01.html")
    typer.echo(f"Report for the maintenance planner: {report_path.absolute()}")


def _limits(st, path: Optional[Path]):
    from analytics.errors import BoreError
    from pipelines.fleet import load_limits

    try:
        return load_limits(st.root, path)
    except BoreError as exc:
        _fail(str(exc))


def _refresh(st, launchers: list[str], lim) -> None:
    """Recompute the fleet datasets of ``launchers`` and say what is open."""
    from pipelines.fleet import refresh_launcher

    for lid in launchers:
        n = refresh_launcher(st, lid, lim)
        typer.echo(f"launcher {lid}: {n['trends']} trends, {n['findings']} finding(s), "
                   f"{n['open_alerts']} open alert(s) of {n['alerts']} (limits: {lim.source})")


@app.command()
def refresh(
    launcher: Optional[List[str]] = typer.Option(None, help="Launcher id (repeatable); default: every launcher."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    limits: Optional[Path] = typer.Option(None, help="Limits file (TOML); default STORE/limits.toml, else the example."),
):
    """Recompute trends, forecasts, findings, the wear-rate map and alerts (after changing the limits)."""
    st = _store(store)
    lim = _limits(st, limits)
    ids = launcher or st.query("SELECT DISTINCT launcher_id FROM runs ORDER BY 1").column(0).to_pylist()
    _refresh(st, ids, lim)


@app.command()
def repeatability(
    launcher: str = typer.Option(..., help="Launcher id."),
    shot_count: Optional[int] = typer.Option(None, help="Only this shot count (default: every shot count with repeats)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
):
    """Intraclass correlation ICC(2,1) with its 95 % interval between repeated inspections at the same
    shot count, for straightness (side_um, arch_um) and the deviation grid (deviation_um)."""
    import pyarrow as pa

    from pipelines.fleet import repeatability as rep

    st = _store(store)
    rows = rep(st, launcher, shot_count)
    if not rows:
        _fail(f"launcher {launcher}: no shot count has two or more inspections to compare", code=1)
    cols = ["shot_count", "quantity", "n_runs", "n_targets", "icc", "ci_low", "ci_high"]
    table = pa.table({c: [r[c] if not isinstance(r[c], float) else round(r[c], 4) for r in rows] for c in cols})
    print_table(table)
    typer.echo(f"ICC: {rows[0]['icc_type']}, 95 % interval (pingouin.intraclass_corr)")


@app.command()
def report(
    launcher: str = typer.Option(..., help="Launcher id."),
    out: Optional[Path] = typer.Option(None, help="HTML file to write (default: report-LAUNCHER.html)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
):
    """Write one self-contained HTML report for a maintenance planner: open alerts first, findings since
    the last inspection, runs, the latest deviation map, straightness, trends with limits and forecasts."""
    from analytics.errors import BoreError
    from pipelines.report import write_report

    st = _store(store)
    try:
        path = write_report(st, launcher, out or Path(f"report-{launcher}.html"))
    except BoreError as exc:
        _fail(str(exc))
    typer.echo(f"report written: {path.absolute()}")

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


def _rows_table(rows: list[dict]):
    import pyarrow as pa

    return pa.table({k: [r.get(k) for r in rows] for k in rows[0]})


@bench_app.command("registration")
def bench_registration(
    run_dir: Optional[Path] = typer.Argument(None, help="A bore-run/1 run to register (default: simulate one)."),
    frames: int = typer.Option(833, min=10, help="Frames of the simulated run."),
    points: int = typer.Option(2000, min=100, help="Points per frame of the simulated run."),
    shots: int = typer.Option(300, min=0, help="Shot count of the simulated run (its wear)."),
    seed: int = typer.Option(0, help="Seed of the simulated run."),
    repeats: int = typer.Option(3, min=1, help="Timed repeats (the best is reported)."),
    open3d: bool = typer.Option(True, "--open3d/--no-open3d", help="Run the Open3D ICP peer (about 20 s)."),
):
    """The method's comparison (its Table 2): each coarse method followed by TrICP, then plain ICP,
    the point-to-line variant (the default) and Open3D's ICP on the same frames; pose errors against
    the simulated truth. Then live registration throughput."""
    from pipelines.bench import bench_run, live_table, registration_table

    br = bench_run(run_dir, frames, points, shots, seed)
    typer.echo(f"run: {br.label}; {br.frames.n_frames} frames, {int(br.frames.counts.sum())} points")
    rows = registration_table(br, repeats=repeats, with_open3d=open3d)
    print_table(_rows_table(rows))
    live = live_table(br)
    typer.echo("Live registration (frames pushed one at a time, registered per chunk):")
    print_table(_rows_table(live))
    default = next(r for r in rows if r["fine"] == "p2l")
    peers = [r for r in rows if r["fine"].startswith("open3d")]
    summary = [{"figure": "default registration total_s (LS coarse + p2l)", "value": default["total_s"], "target": "<= 0.25"},
               {"figure": "default pose_p99_um", "value": default["pose_p99_um"], "target": "<= 10"},
               {"figure": "live frames_per_s (chunk 1)", "value": live[0]["frames_per_s"], "target": ">= 600"}]
    if peers:
        alone, fine_only = peers
        summary[1:1] = [
            {"figure": "speed-up over Open3D alone (its total / ours, x)",
             "value": alone["total_s"] / default["total_s"], "target": ">= 50"},
            {"figure": "speed-up over Open3D as a fine stage (its fine_s / ours, x)",
             "value": fine_only["fine_s"] / default["fine_s"], "target": "(fine stage only)"}]
    print_table(_rows_table(summary))


@bench_app.command("ingest")
def bench_ingest(
    sizes: str = typer.Option("833,5000", help="Run sizes in frames, comma-separated."),
    points: int = typer.Option(2000, min=100, help="Points per frame."),
):
    """Whole-run ingest (read, register, grid, straightness, write) of simulated runs, each in a fresh
    `bore ingest` process: wall time (start-up included) and peak memory."""
    from pipelines.bench import ingest_table

    rows = ingest_table(_ints(sizes, "--sizes"), points)
    print_table(_rows_table(rows))


# ---------------------------------------------------------------------------- trolley side (issue 6)
@app.command()
def calibrate(
    images: List[Path] = typer.Argument(..., help="Checkerboard images (PNG/TIFF...), the board at varied angles, at least 3."),
    plane: List[Path] = typer.Option(..., "--plane", help="Image(s) of the board held in the laser plane (repeat the option for more)."),
    out: Path = typer.Option(Path("calibration.json"), help="Calibration file to write (bore-calibration/1)."),
    board: str = typer.Option("9x6", help="Inner corners of the checkerboard, COLSxROWS."),
    square_mm: float = typer.Option(8.0, help="Checkerboard square size (mm)."),
    plane_origin_mm: str = typer.Option("-32,-20", help="Laser-plane position (x_mm,y_mm) of the plane target's first inner corner."),
):
    """Calibrate the trolley camera: intrinsics and distortion from checkerboard views (Zhang), then
    the laser-plane homography (eq. 2) from views of the board held in the laser plane. Prints the
    reprojection error per view and writes the calibration file."""
    import pyarrow as pa

    from analytics.errors import BoreError
    from pipelines.trolley import calibrate_files, parse_board

    try:
        origin = tuple(float(v) for v in plane_origin_mm.split(","))
        if len(origin) != 2:
            raise ValueError
    except ValueError:
        _fail(f"--plane-origin-mm: expected two numbers x_mm,y_mm, got {plane_origin_mm!r}")
    try:
        rep = calibrate_files(images, plane, parse_board(board, square_mm), origin)
        rep.camera.save(out)
    except BoreError as exc:
        _fail(str(exc))
    cam = rep.camera
    used = [str(p) for p in images if not any(r.startswith(f"{p}:") for r in rep.rejected)]
    print_table(pa.table({"view": used + [str(p) for p in plane if not any(r.startswith(f"{p}:") for r in rep.rejected)],
                         "kind": ["checkerboard"] * len(used) + ["laser plane"] * len(rep.plane_view_rms_px),
                         "rms_px": [round(v, 4) for v in rep.view_rms_px + rep.plane_view_rms_px]}))
    for r in rep.rejected:
        typer.echo(f"  not used: {r}")
    k, d = cam.K, cam.dist
    typer.echo(f"fx_px {k[0, 0]:.3f}  fy_px {k[1, 1]:.3f}  cx_px {k[0, 2]:.3f}  cy_px {k[1, 2]:.3f}  "
               f"k1 {d[0]:.5f} k2 {d[1]:.5f} p1 {d[2]:.6f} p2 {d[3]:.6f}")
    typer.echo(f"reprojection rms_px: intrinsics {cam.intrinsics_rms_px:.4f} ({cam.n_views} views), "
               f"laser plane {cam.plane_rms_px:.4f}; plane scale {cam.mm_per_px():.4f} mm per px")
    typer.echo(f"wrote {out}")


@app.command("simulate-trolley")
def simulate_trolley(
    out: Path = typer.Argument(..., help="Folder to write into."),
    launcher: str = typer.Option("L01", help="Launcher id."),
    shots: int = typer.Option(600, min=0, help="Shot count of the simulated bore."),
    frames: int = typer.Option(20, min=2, help="Frames (camera images) of the raw run."),
    seed: int = typer.Option(0, help="Seed of the launcher and the noise."),
    boards: bool = typer.Option(False, "--boards", help="Also render calibration images (checkerboards) into OUT/calibration-images."),
):
    """The virtual trolley: render a raw run (camera images of a simulated bore, bore-raw-run/1) and,
    with --boards, checkerboard images to try 'bore calibrate' on."""
    from pipelines.trolley import simulate_boards, simulate_trolley_run

    path = simulate_trolley_run(out, launcher, shots, frames, seed)
    typer.echo(f"wrote raw run {path} ({frames} frames, 1280 x 1024 px)")
    if boards:
        b = simulate_boards(out / "calibration-images", seed=seed)
        typer.echo(f"wrote {len(b['boards'])} checkerboard images and {b['plane'][0]} into {out / 'calibration-images'}; try:\n"
                   f"  bore calibrate {out / 'calibration-images'}/board-*.png --plane {b['plane'][0]} --out calibration.json")


@app.command()
def extract(
    raw_run: Path = typer.Argument(..., help="Raw run folder (bore-raw-run/1: images/, calibration.json, frames.parquet)."),
    out_run: Path = typer.Argument(..., help="bore-run/1 run folder to write (replaced if it exists)."),
    workers: int = typer.Option(2, min=1, help="Threads decoding and extracting images."),
):
    """Extract the ring stripe and the dot-laser spot of every image of a raw run, in laser-plane mm,
    and write a bore-run/1 run ('bore ingest' also accepts raw runs directly)."""
    from analytics.errors import BoreError
    from sensors.raw import extract_raw_run

    t0 = __import__("time").perf_counter()
    try:
        def progress(k, n):
            if k == n or k % max(1, n // 10) == 0:
                typer.echo(f"extracted {k}/{n} frames", err=True)
        path = extract_raw_run(raw_run, out_run, workers=workers, progress=progress)
    except BoreError as exc:
        _fail(str(exc))
    typer.echo(f"wrote {path} in {__import__('time').perf_counter() - t0:.1f} s")


@app.command()
def acquire(
    trolley: str = typer.Option(..., help="Trolley controller port: /dev/ttyUSB0, socket://host:port, or sim:// for the virtual trolley "
                                          "(sim://?silent_after=N&corrupt_at=i,j&time_scale=X injects faults / speeds the clock)."),
    rangefinder: str = typer.Option(..., help="Rangefinder port (as --trolley)."),
    camera: str = typer.Option(..., help="Camera source: sim:// (the virtual trolley's camera) or a folder of images to replay."),
    out: Path = typer.Option(..., help="Raw run folder to write (must be new or empty)."),
    turntable: Optional[str] = typer.Option(None, help="Turntable port of the spatial positioning device (homed at the start)."),
    frames: int = typer.Option(20, min=1, help="Frames to record (one per 6 mm step)."),
    calibration: Optional[Path] = typer.Option(None, help="Calibration file (bore-calibration/1); default for sim://: the virtual camera's."),
    profile: Optional[Path] = typer.Option(None, help="Design profile; default: the concave R60 example."),
    launcher: str = typer.Option("L01", help="Launcher id."),
    shots: int = typer.Option(600, min=0, help="Shot count of the launcher at this inspection."),
    run_id: Optional[str] = typer.Option(None, help="Run id (default LAUNCHER-SHOTS-a)."),
    settle_s: float = typer.Option(0.2, min=0, help="Wait after each step before capturing (s)."),
    timeout_s: float = typer.Option(0.5, min=0.01, help="Device answer timeout per attempt (s)."),
    retries: int = typer.Option(2, min=0, help="Further attempts after a timeout or a bad checksum."),
    seed: int = typer.Option(0, help="Seed of the virtual trolley's bore and noise."),
    force: bool = typer.Option(False, "--force", help="Replace OUT if it is not empty."),
):
    """Record a raw run step by step (move, settle, capture, range) with a progress bar and live
    registration numbers; DONE is written only after the last frame, so an interrupted or failed
    acquisition is never ingested."""
    from analytics.errors import BoreError
    from pipelines.trolley import Ports, preview, run_acquisition
    from sensors.runformat import default_profile_path, load_profile
    from sensors.simulator import run_id_for

    prof = load_profile(profile or default_profile_path())
    meta = {"format": "bore-raw-run/1", "run_id": run_id or run_id_for(launcher, shots), "launcher_id": launcher,
            "shot_count": shots, "trolley": {"id": "T-VIRTUAL" if trolley.startswith("sim://") else "T1",
                                              "wheelbase_mm": 150.0, "step_mm": 6.0, "reflector_to_laser_plane_mm": 85.0},
            "range_offset_mm": 12.0, "notes": "bore acquire"}
    state = {}

    def on_frame(rec):
        cam = state.get("camera")
        if cam is None:
            from sensors.camera import CameraModel

            cam = state["camera"] = CameraModel.load(out / "calibration.json")
        pv = preview(rec.image, cam, prof)
        done = rec.frame + 1
        bar = "#" * int(30 * done / frames) + "." * (30 - int(30 * done / frames))
        reg = (f"rms_um {pv['rms_um']:6.2f} roll_mrad {pv['roll_mrad']:7.3f} tx_mm {pv['tx_mm']:7.4f} ty_mm {pv['ty_mm']:7.4f}"
               if "rms_um" in pv else f"not registered: {pv.get('error')}")
        typer.echo(f"[{bar}] {done}/{frames}  z_mm {rec.z_trolley_mm:8.2f}  range_mm {rec.range_mm:8.3f}  "
                   f"points {pv['points']:5d}  {reg}")

    try:
        path, retried = run_acquisition(Ports(trolley, rangefinder, camera, turntable), out, meta, frames, settle_s,
                                        timeout_s, retries, calibration, profile, seed, on_frame, overwrite=force)
    except BoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        typer.echo(f"acquisition stopped: {out} is incomplete (no DONE) and will not be ingested", err=True)
        raise typer.Exit(1)
    extra = ", ".join(f"{k} {v}" for k, v in retried.items() if v)
    typer.echo(f"wrote {path} ({frames} frames, DONE){'; retried: ' + extra if extra else ''}")


@bench_app.command("extraction")
def bench_extraction(
    frames: int = typer.Option(120, min=10, help="Frames to extract (rendered 1280 x 1024 px, repeated)."),
):
    """Stripe + spot extraction throughput on rendered 1280 x 1024 frames (limit: >= 60 frames/s)."""
    import pyarrow as pa

    from pipelines.trolley import bench_extraction as run

    rows = run(frames)
    print_table(pa.table({k: [r[k] for r in rows] for k in rows[0]}))


@bench_app.command("trolley")
def bench_trolley(
    seeds: int = typer.Option(3, min=1, help="Simulated launchers (seeds 0..N-1)."),
    frames: int = typer.Option(60, min=5, help="Rendered frames per run."),
    speckle: float = typer.Option(0.15, min=0, help="Relative speckle RMS of the rendered stripe."),
    calibrated: bool = typer.Option(True, help="Also extract with a camera calibrated from rendered checkerboards."),
):
    """Pixels-to-grid accuracy on the virtual trolley's 1280 x 1024 frames of known bores (600 shots):
    deviation grid error after registration (limit p99 <= 30 um), spot error (< 10 um), and with
    --calibrated the calibration figures (focal error < 0.2 %, rms < 0.1 px)."""
    import pyarrow as pa

    from pipelines.trolley import bench_rendered_accuracy
    from sensors.render import RenderConfig

    rows = []
    for seed in range(seeds):
        for cal in ([False, True] if calibrated else [False]):
            rows.append(bench_rendered_accuracy(seed, frames, render_cfg=RenderConfig(speckle=speckle), calibrated=cal))
            typer.echo(f"  seed {seed}, {'calibrated' if cal else 'true'} camera: done", err=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    print_table(pa.table({k: [r.get(k) for r in rows] for k in keys}))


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
