"""``bore bench ingest``: what a user waits for, measured on whole ``bore`` processes.

(a) one 833-frame x 2,000-point run: a whole ``bore ingest`` in a fresh process, start-up and the
launcher refresh included (wall s and peak RSS MB, best of the repeats), and the same run
registered by the Open3D peer (``pipelines.bench.open3d_peer``, a fresh process too, timed once in
the same bench run, between our repeats): the speed-up is the peer's wall s over the median of ours
(target >= 15x);
(b) a batch of 6 such runs of one launcher in one ``bore ingest`` call (total wall s, and s per run
after the first: (total - single) / (n - 1), each batch timed right after a one-run ingest, the
median of the repeats), against its **compute per run**: the median over the
batch's runs after the first of the stage times each stored (``timings_s`` of its config.json:
read_s + register_s + grid_s + straightness_summary_s + size_s, the run's own work, in-process); the batch
may cost at most 1.3x that per run (checks, the store write, the catalog and the launcher refresh
are the rest); (c) ``bore query`` of a one-row answer (wall s, best of the repeats; its ratio to a
bare DuckDB process and the start-up of ``bore --version``/``--help`` are ``pipelines.bench.startup``'s);
(d) runs of other sizes (5,000 frames: the memory target), with and without the refresh, with the
stage timings the ingest stored. Targets: ``BENCH_TARGETS``.

Every command runs in a fresh process started from a small launcher process: Linux carries a
process's peak RSS across fork+exec, so a child forked from this (large) process would report this
process's peak; the launcher reports its own child's wall time and peak RSS instead.
"""
from __future__ import annotations

import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import pipelines
from sensors.campaign import simulate_campaign
from sensors.simulator import ScanConfig

from .targets import BENCH_TARGETS

_LAUNCHER = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
             "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL); "
             "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, r.returncode)")
ONE_ROW_SQL = "SELECT count(*) AS n FROM runs"
#: what a run's config.json times of its own work (pipelines.processing, pipelines.service)
COMPUTE_STAGES = ("read_s", "register_s", "grid_s", "straightness_summary_s", "size_s")


def bore_command(*args: str) -> list[str]:
    """``bore ARGS`` as this interpreter running this checkout's ``pipelines.cli``."""
    return [sys.executable, "-m", "pipelines.cli", *map(str, args)]


def _env() -> dict:
    root = str(Path(pipelines.__file__).resolve().parents[1])  # benchmark the code that is running
    return {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p)}


def measure(cmd: list[str]) -> tuple[float, float]:
    """(wall s, peak RSS MB) of one command in a fresh process; a failure raises naming the command."""
    out = subprocess.run([sys.executable, "-c", _LAUNCHER, *cmd], capture_output=True, text=True, check=True,
                         env=_env())
    wall, maxrss_kb, code = out.stdout.split()
    if code != "0":
        why = out.stderr.strip().splitlines()[-1:] or [""]
        raise RuntimeError(f"bore {' '.join(cmd[3:])} failed with exit code {code}: {why[0]}")
    return float(wall), int(maxrss_kb) / 1024


def best_of(cmd: list[str], repeats: int) -> tuple[float, float]:
    """The best wall s and the best peak RSS MB of ``repeats`` runs of ``cmd``."""
    runs = [measure(cmd) for _ in range(max(1, repeats))]
    return min(r[0] for r in runs), min(r[1] for r in runs)


def peer_command(run_dir: Path, out: Path) -> list[str]:
    """The Open3D peer (``pipelines.bench.open3d_peer``) of ``run_dir`` as a fresh process."""
    return [sys.executable, "-m", "pipelines.bench.open3d_peer", str(run_dir), str(out)]


def compute_per_run_s(store: Path, skip_first: bool = True) -> float:
    """The median, over the runs of ``store`` (after the first by shot count), of each run's own
    work as its config.json timed it (:data:`COMPUTE_STAGES`, s)."""
    docs = []
    for cfg in store.glob("runs/*/*/*/v=*/config.json"):
        shots = int(cfg.parts[-4].split("=")[1])
        docs.append((shots, sum(json.loads(cfg.read_text())["timings_s"].get(k, 0.0) for k in COMPUTE_STAGES)))
    docs.sort()
    values = [v for _, v in (docs[1:] if skip_first and len(docs) > 1 else docs)]
    return statistics.median(values) if values else float("nan")


def make_runs(out: Path, n_runs: int, frames: int, points: int, seed: int = 0) -> list[Path]:
    """``n_runs`` inspections of launcher L01 (300 shots apart) of ``frames`` x ``points``."""
    scan = ScanConfig(n_frames=frames, points_per_frame=points)
    return simulate_campaign(out, launcher_id="L01", shots=tuple(300 * (k + 1) for k in range(n_runs)),
                             scan=scan, seed=seed)


def figure_row(target_name: str | None, figure: str, value: float) -> dict:
    if target_name is None:
        return {"figure": figure, "value": round(value, 3), "target": "", "met": None}
    t = BENCH_TARGETS[target_name]
    return {"figure": figure, "value": round(value, 3), "target": t.text(), "met": t.met(value)}


def ingest_figures(frames: int = 833, points: int = 2000, batch: int = 6, repeats: int = 3,
                   workdir: Path | None = None, echo=None, peer: bool = True, startup_runs: int = 5) -> list[dict]:
    """Figures (a)-(c): one run (and the Open3D peer's, with ``peer``), a batch of ``batch`` runs
    against its compute per run, a one-row query, and the start-up ratios of ``pipelines.bench.startup``
    (medians of ``startup_runs``; 0: none); each with its target."""
    say = echo or (lambda _msg: None)
    root = Path(workdir or tempfile.mkdtemp(prefix="bore-bench-"))
    try:
        say(f"simulating 1 + {batch} runs of {frames} frames x {points} points into {root}")
        single = make_runs(root / "single", 1, frames, points)[0]
        make_runs(root / "batch", batch, frames, points, seed=1)
        cmd = bore_command("ingest", single, "--store", root / "store-single")
        measure(cmd)  # one untimed ingest, so the numba cache is warm, as it is after installation
        n = max(1, repeats)
        before = (n + 1) // 2 if peer else n  # ours on both sides of the peer's run: the load drifts
        say(f"timing bore ingest of one run ({n} times{', around the Open3D peer' if peer else ''})")
        singles = [measure(cmd) for _ in range(before)]
        peer_wall = float("nan")
        if peer:
            say("timing the Open3D peer on the same run (once; about 30 s on a quiet 2-core machine)")
            peer_wall = measure(peer_command(single, root / "open3d-poses.parquet"))[0]
        singles += [measure(cmd) for _ in range(n - before)]
        wall, rss = min(r[0] for r in singles), min(r[1] for r in singles)
        median_wall = statistics.median(r[0] for r in singles)
        say(f"timing bore ingest of a batch of {batch} runs ({n} times, each beside a one-run ingest)")
        totals, per_runs = [], []
        for k in range(n):  # the batch and the one-run ingest it is compared with, back to back
            one = measure(cmd)[0]
            totals.append(measure(bore_command("ingest", root / "batch", "--store", root / f"store-batch-{k}"))[0])
            per_runs.append((totals[-1] - one) / max(batch - 1, 1))
        total, per_run = min(totals), statistics.median(per_runs)
        compute = statistics.median(compute_per_run_s(root / f"store-batch-{k}") for k in range(n))
        say(f"timing bore query (best of {repeats})")
        q_wall, _ = best_of(bore_command("query", "--store", root / "store-batch-0", ONE_ROW_SQL), repeats)
        start_rows = []
        if startup_runs > 0:
            from .startup import startup_figures

            start_rows = startup_figures(root / "store-batch-0", startup_runs, echo=say)
    finally:
        if workdir is None:
            shutil.rmtree(root, ignore_errors=True)
    size = f"{frames} frames x {points} points"
    rows = [figure_row("ingest_833_wall_s", f"bore ingest, one run of {size}: wall_s (best)", wall),
            figure_row(None, f"bore ingest, one run of {size}: wall_s (median of {len(singles)})", median_wall),
            figure_row("ingest_833_peak_rss_mb", f"bore ingest, one run of {size}: peak_rss_mb", rss)]
    if peer:
        rows += [figure_row(None, "Open3D peer, the same run registered frame by frame: wall_s", peer_wall),
                 figure_row("ingest_speedup_over_open3d_x", "speed-up of bore ingest over the Open3D peer "
                            "(its wall_s / our median, x)", peer_wall / median_wall)]
    rows.append(figure_row(None, f"bore ingest, a batch of {batch} such runs: total wall_s", total))
    if batch > 1:
        rows += [figure_row("batch_s_per_run_after_first", "batch: s_per_run after the first ((total - one) / "
                            f"{batch - 1}, median of {n})", per_run),
                 figure_row(None, "batch: compute per run after the first (read + register + grid + straightness, "
                            "in-process, median): s", compute),
                 figure_row("batch_over_compute_x", "batch: s_per_run after the first / compute per run (x)",
                            per_run / compute)]
    rows.append(figure_row("query_one_row_wall_s", f"bore query '{ONE_ROW_SQL}': wall_s", q_wall))
    return rows + start_rows


def size_rows(sizes=(5000,), points: int = 2000, repeats: int = 1, workdir: Path | None = None,
              echo=None) -> list[dict]:
    """Figure (d): ``bore ingest`` of one run of each size, with the launcher refresh that follows by
    default and without it (``--no-refresh``), with the stage timings the ingest stored. ``echo``
    is told each stage."""
    say = echo or (lambda _msg: None)
    root = Path(workdir or tempfile.mkdtemp(prefix="bore-bench-"))
    rows = []
    try:
        for n in sizes:
            say(f"simulating a run of {n} frames x {points} points")
            run_dir = make_runs(root / f"size-{n}", 1, n, points, seed=n)[0]
            store = root / f"store-{n}"
            base = bore_command("ingest", run_dir, "--store", store)
            say(f"timing bore ingest of the {n}-frame run, with and without the refresh")
            measure(base)  # warm the numba cache
            for refresh in (True, False):
                wall, rss = best_of(base + ([] if refresh else ["--no-refresh"]), repeats)
                cfg = json.loads(max(store.glob("runs/*/*/*/v=*/config.json")).read_text())  # the newest version
                target = BENCH_TARGETS.get(f"ingest_{n}_peak_rss_mb")
                rows.append({"frames": n, "points_per_frame": points, "refresh": refresh, "wall_s": round(wall, 3),
                             "peak_rss_mb": round(rss, 1), "rss_target": target.text() if target else "",
                             "rss_met": target.met(rss) if target else None,
                             **{k: round(v, 3) for k, v in cfg["timings_s"].items()}})
    finally:
        if workdir is None:
            shutil.rmtree(root, ignore_errors=True)
    return rows
