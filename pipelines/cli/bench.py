"""``bore bench ...``: the benchmarks of ``pipelines.bench``, printed as tables with their targets
(``pipelines.bench.targets``: BENCH_TARGETS for speed and memory, ACCEPTANCE for accuracy)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._common import ints
from ._help import BoreCommand, BoreGroup
from ._output import print_table, rows_table

bench_app = typer.Typer(cls=BoreGroup, no_args_is_help=True, help="Benchmarks that measure the service's figures and print a table "
                                                   "with each figure's target.")


@bench_app.command("accuracy", cls=BoreCommand)
def accuracy(
    seeds: int = typer.Option(3, min=1, help="Simulated launchers (seeds 0..N-1); not with --family (the split fixes them)."),
    shots: Optional[str] = typer.Option(None, help="Shot counts, comma-separated (default 0,600; with --family "
                                                   "0,600,1500,3000)."),
    frames: Optional[int] = typer.Option(None, min=20, help="Frames per run (default 800; with --family 200)."),
    family: bool = typer.Option(False, "--family", help="The damage family of issue 18 (sensors.family) through the "
                                                       "ingest path, against its targets."),
    split: str = typer.Option("tuning", help="With --family: tuning, held-out or both. The held-out split is for "
                                             "the final figures only: never tune on it."),
    members: Optional[str] = typer.Option(None, help="With --family: these members only, comma-separated."),
    config: Optional[Path] = typer.Option(None, "--config", exists=True, dir_okay=False,
                                          help="With --family: stage settings (JSON), as bore ingest --config."),
    as_json: bool = typer.Option(False, "--json", help="With --family: print the runs, the table and the worst rows "
                                                       "as JSON."),
):
    """Registration, deviation and straightness accuracy against the simulator's truth.

    Under the foundation issue's conditions (2,000 points, 10 um noise, 0.8 % outliers, 7 deg occlusion,
    4 deg roll, 2 mm offset, a 5 mm foreign body), the worst of each against its acceptance limit.
    With --family: every member of a split of the damage family x shots x the split's seeds, through
    the same path as bore ingest, one row per member and shot count (worst over seeds) with the
    targets of issue 18 item 4 it exceeds ("fails"; "missing": not judged, the figure is absent),
    then the worst row of each split."""
    from dataclasses import asdict

    if family:
        _family(shots, frames or 200, split, members, config, as_json)
        return
    from pipelines.bench.accuracy import accuracy_row, worst_rows

    rows = []
    for seed in range(seeds):
        for sh in ints(shots or "0,600", "--shots"):
            rows.append(accuracy_row(seed, sh, frames or 800))
            typer.echo(f"  seed {seed}, {sh} shots: done", err=True)
    print_table(rows_table([asdict(r) for r in rows]))
    print_table(rows_table(worst_rows(rows)))


def _family(shots, frames, split, members, config, as_json):
    import json

    from pipelines.bench.family import DEFAULT_SHOTS, family_rows, json_summary, member_table, select_members, worst_of_split
    from pipelines.config import load_pipeline_config

    from ._output import fail

    try:
        selection = select_members(split, [m.strip() for m in members.split(",") if m.strip()] if members else None)
    except ValueError as exc:
        fail(str(exc))
    cfg = load_pipeline_config(config)
    rows = family_rows(selection, ints(shots, "--shots") if shots else DEFAULT_SHOTS, frames, cfg,
                       progress=lambda line: typer.echo(line, err=True))
    if as_json:
        typer.echo(json.dumps(json_summary(rows), indent=1))
        return
    table = member_table(rows)
    cols = ("split", "member", "shots", "unworn", "pose_p99_um", "tx_p99_um", "roll_p99_mrad", "ty_hf_p99_um",
            "grid_p99_um", "insulator_p99_um", "side_rms_um", "arch_rms_um", "ty_coverage", "cell_coverage",
            "size_p99_um", "blocking_ok", "fails", "missing")
    print_table(rows_table([{k: _cell(r[k], k) for k in cols} for r in table]))
    for sp in dict.fromkeys(r["split"] for r in table):
        typer.echo(f"Worst of the {sp} split:")
        print_table(rows_table([{k: _cell(v, w["figure"] if k == "worst" else k) for k, v in w.items()}
                                for w in worst_of_split(table, sp)]))


def _cell(v, name: str):
    """A family table cell: a figure as text (NaN, i.e. not measured: "-"), anything else as is."""
    if not isinstance(v, float):
        return v
    if v != v:
        return "-"
    return f"{v:.3f}" if name.endswith("_mrad") or name.endswith("coverage") else f"{v:.1f}"


@bench_app.command("registration", cls=BoreCommand)
def registration(
    run_dir: Optional[Path] = typer.Argument(None, exists=True, file_okay=False, metavar="RUN_DIR", help="A bore-run/1 run to register (default: simulate one)."),
    frames: int = typer.Option(833, min=10, help="Frames of the simulated run."),
    points: int = typer.Option(2000, min=100, help="Points per frame of the simulated run."),
    shots: int = typer.Option(300, min=0, help="Shot count of the simulated run (its wear)."),
    seed: int = typer.Option(0, help="Seed of the simulated run."),
    repeats: int = typer.Option(3, min=1, help="Timed repeats (the best is reported)."),
    open3d: bool = typer.Option(True, "--open3d/--no-open3d", help="Run the Open3D ICP peer (about 20 s)."),
):
    """The method's comparison of registration methods (its Table 2), timed, with pose errors.

    Each coarse method followed by TrICP, then plain ICP,
    the point-to-line variant (the default) and Open3D's ICP on the same frames; pose errors against
    the simulated truth. Then live registration throughput, and the figures against their targets."""
    from pipelines.bench.registration import bench_run, default_stages, live_table, registration_table, summary_rows

    br = bench_run(run_dir, frames, points, shots, seed)
    typer.echo(f"run: {br.label}; {br.frames.n_frames} frames, {int(br.frames.counts.sum())} points")
    rows = registration_table(br, repeats=repeats, with_open3d=open3d)
    print_table(rows_table(rows))
    typer.echo("The default registration as configured, stage by stage (best of the repeats, seconds):")
    stages = default_stages(br, repeats=repeats)
    print_table(rows_table(stages))
    live = live_table(br)
    typer.echo("Live registration (frames pushed one at a time, registered per chunk; coarse + fine only):")
    print_table(rows_table(live))
    print_table(rows_table(summary_rows(rows, live, stages)))


@bench_app.command("ingest", cls=BoreCommand)
def ingest(
    frames: int = typer.Option(833, min=10, help="Frames of the single run and of each batch run."),
    points: int = typer.Option(2000, min=100, help="Points per frame."),
    batch: int = typer.Option(6, min=1, help="Runs of the batch ingested in one 'bore ingest' call."),
    sizes: str = typer.Option("5000", help="Other run sizes in frames, comma-separated, each ingested alone "
                                           "(with and without the refresh)."),
    repeats: int = typer.Option(3, min=1, help="Timed repeats of each command (the best is reported)."),
    open3d: bool = typer.Option(True, "--open3d/--no-open3d", help="Time the Open3D peer on the single run "
                                                                   "(about 30 s for 833 frames)."),
    startup_runs: int = typer.Option(5, min=0, help="Alternating runs of bore query / bare DuckDB and bore "
                                                    "--version / --help / python -c pass (medians; 0: none)."),
):
    """What a user waits for in 'bore ingest' and 'bore query', each a whole command in a fresh process.

    Start-up and the launcher refresh included: one run's ingest (wall_s, peak_rss_mb) and its speed-up
    over the Open3D peer (the same run registered frame by frame, timed in the same bench run), a
    batch's (total wall_s, s_per_run after the first, and that over the runs' own compute), a
    one-row 'bore query' (wall_s, and its ratio to a bare DuckDB process), 'bore --version' and
    '--help', then runs of other sizes with the time per stage; each figure against its target."""
    from pipelines.bench.ingest import ingest_figures, size_rows

    def say(msg):
        typer.echo(msg, err=True)

    figures = ingest_figures(frames, points, batch, repeats, echo=say, peer=open3d, startup_runs=startup_runs)
    print_table(rows_table(figures))
    print_table(rows_table(size_rows(ints(sizes, "--sizes"), points, echo=say)))


@bench_app.command("extraction", cls=BoreCommand)
def extraction(
    frames: int = typer.Option(120, min=10, help="Frames to extract (rendered 1280 x 1024 px, repeated)."),
):
    """Stripe and spot extraction throughput on rendered 1280 x 1024 frames, against its target.

    The target is BENCH_TARGETS extraction_frames_per_s."""
    from pipelines.bench.trolley import bench_extraction

    print_table(rows_table(bench_extraction(frames)))


@bench_app.command("trolley", cls=BoreCommand)
def trolley(
    seeds: int = typer.Option(3, min=1, help="Simulated launchers (seeds 0..N-1)."),
    frames: int = typer.Option(60, min=5, help="Rendered frames per run."),
    speckle: float = typer.Option(0.15, min=0, help="Relative speckle RMS of the rendered stripe."),
    calibrated: bool = typer.Option(True, help="Also extract with a camera calibrated from rendered checkerboards."),
):
    """Pixels-to-grid accuracy on the virtual trolley's frames of known bores.

    Frames of 1280 x 1024 px at 600 shots: deviation grid error after registration, spot error, and with --calibrated the calibration
    figures (focal error, reprojection rms); the worst of each against its ACCEPTANCE limit."""
    from pipelines.bench.trolley import bench_rendered_accuracy, worst_rows
    from sensors.render import RenderConfig

    rows = []
    for seed in range(seeds):
        for cal in ([False, True] if calibrated else [False]):
            rows.append(bench_rendered_accuracy(seed, frames, render_cfg=RenderConfig(speckle=speckle), calibrated=cal))
            typer.echo(f"  seed {seed}, {'calibrated' if cal else 'true'} camera: done", err=True)
    print_table(rows_table(rows))
    print_table(rows_table(worst_rows(rows)))


@bench_app.command("fleet", cls=BoreCommand)
def fleet(
    store: Optional[Path] = typer.Option(None, help="Store folder to synthesise into (default: a temporary "
                                                    "folder, deleted after). An existing fleet there is reused."),
    scale: float = typer.Option(1.0, min=1e-6, help="Fleet size relative to 20 launchers x 25 inspections x 833 "
                                                    "frames x ~250 bins (~100 M cells); 0.01 for a quick look."),
    repeat: int = typer.Option(3, min=1, help="Times each query runs (best and worst are shown)."),
    queries: bool = typer.Option(True, "--queries/--no-queries", help="Time the queries on the synthesised fleet."),
    refresh_runs: str = typer.Option("3,25,100", help="Runs of one launcher to time a new run's refresh against "
                                                      "(comma-separated; empty: none)."),
    refresh_launchers: int = typer.Option(50, min=0, help="And against one launcher of this many (3 runs each; "
                                                          "0 or 1: not)."),
    refresh_frames: int = typer.Option(833, min=10, help="Frames per run of the refresh cases."),
    reference: bool = typer.Option(True, "--reference/--no-reference",
                                   help="Time a plain ingest of one run of that size, the refresh's yardstick."),
):
    """Time the queries users run on a synthesised fleet-size store, and a launcher's refresh after one
    new run against the runs stored.

    The store is synthesised at the grid level (the real schemas and layout); the queries are a launcher's trend, the worst locations across the fleet, one run's map.
    Prints the timings against their targets and the storage per inspection; then the refresh after one new run (3, 25, 100 runs of one launcher; one of 50 launchers) against a refresh from scratch and a plain ingest of the run."""
    from pipelines.bench.fleet import run_fleet_bench
    from pipelines.bench.refresh import run_refresh_bench

    if queries:
        run_fleet_bench(store, scale, repeat, echo=typer.echo, print_table=print_table)
    runs = ints(refresh_runs, "--refresh-runs") if refresh_runs.strip() else []
    if any(n < 2 for n in runs):
        typer.echo("bore bench fleet: --refresh-runs: expected counts of at least 2 runs", err=True)
        raise typer.Exit(2)
    if runs or refresh_launchers > 1:
        run_refresh_bench(runs, refresh_launchers, refresh_frames, reference, echo=lambda m: typer.echo(m, err=True),
                          print_table=print_table)


@bench_app.command("campaign", cls=BoreCommand)
def campaign(
    workers: str = typer.Option("1,2", help="Worker counts to measure, comma-separated (one run at a time each)."),
    runs: int = typer.Option(6, min=1, help="Runs of the campaign (launchers of 3 runs at 0, 300, 600 shots)."),
    frames: int = typer.Option(833, min=10, help="Frames per run."),
    points: int = typer.Option(2000, min=100, help="Points per frame."),
    concurrent_runs: int = typer.Option(4, min=1, help="Dagster runs at once (the run queue's max_concurrent_runs)."),
    machines: str = typer.Option("1,2,4,8,16", help="Machine counts of the projection, comma-separated."),
    cores: int = typer.Option(2, min=1, help="Worker processes per machine in the projection."),
):
    """A campaign ingested by the Celery deployment, one task per run (pip install '.[distributed]'; Debian's
    redis-server and postgresql started on 127.0.0.1): for each worker count, runs per minute, DONE
    to queryable seconds per run, the per-run costs and the speed-up; then, on paper, a fleet of 50
    launchers x 25 inspections on N machines projected from the measured per-run costs."""
    from pipelines.bench.campaign import run_campaign_bench

    def say(msg):
        typer.echo(msg, err=True)

    try:
        run_campaign_bench(ints(workers, "--workers"), runs, frames, points, concurrent_runs,
                           ints(machines, "--machines"), cores, echo=say, print_table=lambda rows: print_table(rows_table(rows)))
    except RuntimeError as exc:
        typer.echo(f"bore bench campaign: {exc}", err=True)
        raise typer.Exit(1)


@bench_app.command("live", cls=BoreCommand)
def live(
    deployment: str = typer.Option("local,celery", help="Deployments, comma-separated: local (as make dagster "
                                   "starts it: the UI, the daemon and one code server, warm run workers), dev (the same "
                                   "under dagster dev, for comparison) and celery (dagster-daemon + Celery workers, "
                                   "redis-server and PostgreSQL on 127.0.0.1)."),
    workers: str = typer.Option("1,2", help="Worker counts, comma-separated (warm run workers, or Celery workers)."),
    runs: int = typer.Option(6, min=1, help="Runs of the campaign (launchers of 3 runs at 0, 300, 600 shots)."),
    frames: int = typer.Option(833, min=10, help="Frames per run."),
    points: int = typer.Option(2000, min=100, help="Points per frame."),
    gap_s: float = typer.Option(2.0, "--gap-s", min=0.0, help="Seconds between two runs' DONE (the trolley's pace)."),
    concurrent_runs: int = typer.Option(4, min=1, help="The run queue's max_concurrent_runs (celery)."),
    idle_s: float = typer.Option(60.0, "--idle-s", min=1.0, help="Seconds of idle CPU measured after each "
                                  "campaign (60: a whole number of the inbox's and the fleet sensor's 10- and 30-s ticks)."),
):
    """The deployment on loopback, driven only by its sensors: a campaign dropped into the inbox (files
    first, DONE last); per deployment and worker count, DONE to queryable per run (median, max), runs
    per minute, the fleet refresh and the idle CPU; then the same runs through one plain `bore ingest`
    process each, timed in the same sitting, and the ratios (docs/benchmarks.md#live-ingestion)."""
    from pipelines.bench.live import run_live_bench

    kinds = [k.strip() for k in deployment.split(",") if k.strip()]
    bad = sorted(set(kinds) - {"local", "dev", "celery"})
    if bad or not kinds:
        typer.echo(f"bore bench live: --deployment takes local, dev and/or celery, got {deployment!r}", err=True)
        raise typer.Exit(2)
    try:
        run_live_bench(kinds, ints(workers, "--workers"), runs, frames, points, gap_s, concurrent_runs, idle_s,
                       echo=lambda m: typer.echo(m, err=True), print_table=lambda rows: print_table(rows_table(rows)))
    except RuntimeError as exc:
        typer.echo(f"bore bench live: {exc}", err=True)
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
