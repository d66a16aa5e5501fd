"""The main job end to end on simulated data (``bore demo``, ``make demo``): simulate a launcher's
inspections with a foreign body in the last, ingest them (through the Dagster inbox sensor and
jobs in-process, or straight through the ingest service), print the summaries, the run catalog,
where to look and the open alerts, and write the maintenance planner's report."""
from __future__ import annotations

import shutil
import sys
from pathlib import Path
from typing import Callable, Sequence

from pipelines.cli._output import format_table, rows_table
from pipelines.config import load_pipeline_config
from pipelines.report import write_report
from pipelines.service import ingest_runs, load_limits
from pipelines.settings import get_settings, open_catalog, open_store
from sensors.campaign import simulate_campaign
from sensors.simulator import ScanConfig

LAUNCHER = "L01"

SUMMARY_SQL = ("SELECT run_id, shot_count, region, round(mean_um, 1) AS mean_um, round(p01_um, 1) AS p01_um, "
               "round(p99_um, 1) AS p99_um, round(min_um, 1) AS min_um, round(max_um, 1) AS max_um "
               "FROM region_summary ORDER BY shot_count, region")
TRENDS_SQL = ("SELECT launcher_id, region, metric, round(rate_um_per_shot, 4) AS rate_um_per_shot, n_runs "
              "FROM wear_trends WHERE metric IN ('mean_um', 'p99_um', 'min_um') ORDER BY region, metric")
STRAIGHTNESS_SQL = ("SELECT run_id, round(max(abs(side_um)), 1) AS max_side_um, round(max(abs(arch_um)), 1) AS max_arch_um "
                    "FROM straightness GROUP BY run_id ORDER BY run_id")
ALERTS_SQL = ("SELECT level, region, metric, round(value, 1) AS value, threshold, message FROM alerts "
              "WHERE status = 'open' ORDER BY CASE level WHEN 'limit' THEN 0 WHEN 'warning' THEN 1 ELSE 2 END")
CATALOG_COLUMNS = ("run_id", "status", "reason", "front_end", "duration_s")


def bore_executable() -> str:
    """The absolute path of the ``bore`` command to suggest (this process's, else the one on PATH,
    else the one beside this interpreter), or ``python -m pipelines.cli``."""
    argv0 = Path(sys.argv[0])
    if argv0.name == "bore" and argv0.exists():
        return str(argv0.resolve())
    found = shutil.which("bore")
    if found:
        return str(Path(found).resolve())
    beside = Path(sys.executable).with_name("bore")
    if beside.exists():
        return str(beside)
    return f"{Path(sys.executable).absolute()} -m pipelines.cli"


def run_demo(out: Path, frames: int = 833, seed: int = 0, dagster: bool = True,
             shots: Sequence[int] = (0, 300, 600), echo: Callable[[str], None] = print) -> Path:
    """Run the demo into ``out`` (``runs/``, ``store/``, ``dagster_home/``, the report); returns the
    report's path."""
    out = Path(out).absolute()
    runs_dir, store_dir, home = out / "runs", out / "store", out / "dagster_home"
    shutil.rmtree(runs_dir, ignore_errors=True)
    echo(f"1/3 simulating {len(shots)} inspections of launcher {LAUNCHER} at {', '.join(map(str, shots))} shots "
         f"({frames} frames each, a foreign body in the last) into {runs_dir}")
    paths = simulate_campaign(runs_dir, launcher_id=LAUNCHER, shots=shots, scan=ScanConfig(n_frames=frames),
                              seed=seed, foreign_body="last")
    store = open_store(store_dir)
    if dagster:
        from pipelines.dagster.in_process import run_inbox_in_process  # dagster only when asked for

        echo(f"2/3 Dagster, in-process: inbox sensor -> ingest_run_job per run -> fleet_job "
             f"(instance {home}, store {store.root})")
        for line in run_inbox_in_process(runs_dir, store.root, home):
            echo(f"    {line}")
    else:
        echo(f"2/3 ingesting into {store.root}")
        report = ingest_runs(paths, store, open_catalog(store), load_pipeline_config(get_settings().config_path),
                             load_limits(store.root), front_end="demo")
        for rep in report.runs:
            echo(f"    {rep.run_id}: {rep.n_frames} frames, median rms_um {rep.rms_median_um:.2f}, {rep.seconds:.1f} s"
                 if rep.ok else f"    {rep.run_id}: FAILED {rep.reason}")
    _summaries(store, echo)
    _where_to_look(store, runs_dir, home, dagster, echo)
    echo("Open alerts (limits: the packaged EXAMPLE values unless STORE/limits.toml exists):")
    echo(format_table(store.query(ALERTS_SQL)).rstrip("\n"))
    report_path = write_report(store, LAUNCHER, out / f"report-{LAUNCHER}.html", catalog=open_catalog(store))
    echo(f"Report for the maintenance planner: {report_path.absolute()}")
    return report_path


def _summaries(store, echo) -> None:
    echo("3/3 summaries\n")
    for title, sql in (("Region summary per run (deviation, um; + is wear, - is deposit or foreign body):", SUMMARY_SQL),
                       ("Wear trends (Theil-Sen rate over the runs; forecasts and intervals in the wear_trends view "
                        "and the report):", TRENDS_SQL),
                       ("Straightness (max |deviation| from the chord, um):", STRAIGHTNESS_SQL)):
        echo(title)
        echo(format_table(store.query(sql)).rstrip("\n"))
    echo("Run catalog:")
    rows = open_catalog(store).runs()
    echo(format_table(rows_table([{c: r[c] for c in CATALOG_COLUMNS} for r in rows])).rstrip("\n"))


def _where_to_look(store, runs_dir: Path, home: Path, dagster: bool, echo) -> None:
    """Commands to try next, with absolute paths only (they work from any folder)."""
    bore = bore_executable()
    runs_dir, home = Path(runs_dir).absolute(), Path(home).absolute()
    echo("Where to look:")
    echo(f"  {bore} query --store {store.root} \"SELECT * FROM runs\"")
    echo(f"  {bore} runs --store {store.root}")
    echo(f"  {bore} report --launcher {LAUNCHER} --store {store.root}")
    if dagster:
        dg = Path(sys.executable).with_name("dagster")
        echo(f"  DAGSTER_HOME={home} BORE_STORE={store.root} BORE_INBOX={runs_dir} "
             f"{dg if dg.exists() else 'dagster'} dev -m pipelines.dagster.definitions -h 127.0.0.1   (lineage, checks, metadata)")
