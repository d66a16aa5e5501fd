"""``bore bench live``: the deployment on loopback as the range runs it, driven by its own daemon.

For each worker count: ``pipelines.dagster.celery_local`` starts Debian's redis-server and PostgreSQL
on 127.0.0.1, the Celery workers (docker-compose.yml's worker command, one step at a time each) and
``dagster-daemon run -m pipelines.dagster.celery_definitions`` (the sensors, the run queue of
``max_concurrent_runs`` runs, the default run launcher: one ``dagster api execute_run`` process per
run, the orchestrator of its Celery steps). A campaign is then dropped into the inbox as the trolley
delivers it (every file first, ``DONE`` last), one run every ``--gap`` seconds, and nothing else is
done: the inbox sensor requests the runs, the run queue launches them, the fleet sensor refreshes
the launchers once the burst is stored. Measured per run: DONE (the file's mtime) to queryable (the
catalog's ``finished_at``, written once the run is in the store's views). Then the same runs, one
plain ``bore ingest`` process each, timed in the same sitting, and the ratios.

The daemon's idle CPU: after the campaign, the CPU seconds the daemon's process tree (daemon, code
server, its gRPC children) used over ``idle_s`` seconds, as % of one core (``/proc/PID/stat``).

:func:`deliver` and :func:`wait_until` are what ``tests/test_daemon_celery.py`` drives the daemon with.
"""
from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterable

from sensors.simulator import ScanConfig

from .campaign import _campaign


def deliver(run_dir: Path, inbox: Path) -> Path:
    """Copy a run folder into the inbox as the trolley does: every file first, ``DONE`` last (its
    mtime is the delivery time). Returns the inbox copy."""
    dst = Path(inbox) / Path(run_dir).name
    shutil.copytree(run_dir, dst, ignore=shutil.ignore_patterns("DONE"), dirs_exist_ok=True)
    (dst / "DONE").write_text("")
    return dst


def wait_until(what: str, ready: Callable[[], object], timeout_s: float, poll_s: float = 0.5,
               alive: Callable[[], str | None] = lambda: None):
    """Poll ``ready()`` until it is truthy (returned); RuntimeError after ``timeout_s`` or as soon as
    ``alive()`` names a dead process."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = ready()
        if got:
            return got
        dead = alive()
        if dead:
            raise RuntimeError(f"waiting for {what}: {dead}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"waiting for {what}: not done after {timeout_s:.0f} s")
        time.sleep(poll_s)


def _tree(pid: int) -> list[int]:
    """pid and its descendants (from /proc)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo += children.get(p, [])
    return out


def _cpu_s(pids: Iterable[int]) -> float:
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for p in pids:
        try:
            f = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(f[11]) + int(f[12])) / tick  # utime + stime
    return total


def idle_cpu_percent(pid: int, idle_s: float = 20.0) -> float:
    """CPU of ``pid``'s process tree over ``idle_s`` seconds, % of one core (processes that exist at
    both ends; none is expected to come or go while idle)."""
    pids = _tree(pid)
    before, t0 = _cpu_s(pids), time.monotonic()
    time.sleep(idle_s)
    return 100.0 * (_cpu_s(pids) - before) / (time.monotonic() - t0)


def _plain_ingest_s(paths: list[Path], root: Path, env: dict) -> list[float]:
    """One plain ``bore ingest RUN`` process per run, in order, into a fresh folder store (wall s each)."""
    store, out = root / "plain-store", []
    env = {k: v for k, v in env.items() if not k.startswith("BORE_") and k != "DAGSTER_HOME"}
    for p in paths:
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "pipelines.cli", "ingest", str(p), "--store", str(store)],
                           env=env, capture_output=True, text=True, timeout=900)
        if r.returncode:
            raise RuntimeError(f"bore ingest {p.name} failed: {(r.stderr or r.stdout)[-800:]}")
        out.append(time.perf_counter() - t0)
    return out


def measure(n_workers: int, sim: list[Path], root: Path, pg_url: str, gap_s: float, concurrent_runs: int,
            idle_s: float, echo: Callable[[str], None]) -> dict:
    """One campaign through the daemon with ``n_workers`` workers; the figures of one row."""
    import dagster as dg

    from pipelines.dagster.celery_local import local_cluster
    from storage.catalog import Catalog
    from storage.store import Store

    inbox, store_dir = root / "inbox", root / "store"
    inbox.mkdir(parents=True)
    Store(store_dir)
    with local_cluster(root / "cluster", store=str(store_dir), inbox=str(inbox), pg_server_url=pg_url,
                       max_concurrent_runs=concurrent_runs) as cl:
        names = [f"w{i + 1}" for i in range(n_workers)]
        for n in names:
            cl.start_worker(n)
        cl.wait_for_workers(names)
        daemon = cl.start_daemon()
        instance = cl.instance()
        alive = lambda: None if daemon.alive() else f"the daemon died: {daemon.tail()}"  # noqa: E731
        # the daemon is up once its sensors ticked on the empty inbox
        wait_until("the daemon's first inbox tick", lambda: instance.get_ticks(
            _origin_id(instance, "inbox_sensor"), _selector_id(instance, "inbox_sensor"), limit=1)
            if _origin_id(instance, "inbox_sensor") else None, 180, alive=alive)
        echo(f"  {n_workers} worker(s): dropping {len(sim)} runs, one every {gap_s:g} s")
        done_t = {}
        for p in sim:
            dst = deliver(p, inbox)
            done_t[p.name] = (dst / "DONE").stat().st_mtime
            time.sleep(gap_s)
        cat = Catalog(cl.env["BORE_CATALOG_URL"])

        def all_ingested():
            rows = {r["run_id"]: r for r in cat.runs()}
            failed = [k for k, r in rows.items() if r["status"] == "failed"]
            if failed:
                raise RuntimeError(f"runs failed: {failed}")
            return rows if len(rows) == len(sim) and all(r["status"] == "ingested" for r in rows.values()) else None

        rows = wait_until("every run queryable", all_ingested, 300 + 120 * len(sim), alive=alive)
        last_stored = max(r["finished_at"].timestamp() for r in rows.values())

        def fleet_done():
            recs = instance.get_run_records(dg.RunsFilter(job_name="fleet_job",
                                                          statuses=[dg.DagsterRunStatus.SUCCESS]))
            return [r for r in recs if r.start_time and r.start_time >= last_stored - 1] or None

        fleet = wait_until("the fleet sensor's refresh", fleet_done, 300, alive=alive)
        fleet_s = min(r.end_time - r.start_time for r in fleet)
        fleet_lag = min(r.end_time for r in fleet) - last_stored
        time.sleep(2.0)  # let the last run's process exit
        idle = idle_cpu_percent(daemon.popen.pid, idle_s)
        cat.close()
        instance.dispose()
    lag = [rows[k]["finished_at"].timestamp() - done_t[k] for k in done_t]
    span = max(rows[k]["finished_at"].timestamp() for k in done_t) - min(done_t.values())
    return {"workers": n_workers, "runs": len(sim), "done_to_queryable_median_s": round(statistics.median(lag), 1),
            "done_to_queryable_max_s": round(max(lag), 1), "runs_per_min": round(len(sim) / span * 60, 2),
            "fleet_job_s": round(fleet_s, 1), "stored_to_refreshed_s": round(fleet_lag, 1),
            "daemon_idle_cpu_pct": round(idle, 1)}


def _origin_id(instance, sensor: str):
    for s in instance.all_instigator_state():
        if s.name == sensor:
            return s.instigator_origin_id
    return None


def _selector_id(instance, sensor: str):
    for s in instance.all_instigator_state():
        if s.name == sensor:
            return s.selector_id
    return None


def run_live_bench(workers: list[int], runs: int, frames: int, points: int, gap_s: float, concurrent_runs: int,
                   idle_s: float, echo: Callable[[str], None], print_table: Callable[[list[dict]], None]) -> list[dict]:
    """Every worker count's row, then the plain CLI over the same runs and the ratios."""
    from pipelines.dagster.celery_local import local_postgres, unavailable

    why = unavailable()
    if why:
        raise RuntimeError(f"cannot start a loopback deployment: {why}")
    root = Path(tempfile.mkdtemp(prefix="bore-live-"))
    try:
        echo(f"simulating {runs} runs of {frames} frames x {points} points")
        sim = _campaign(root / "sim", runs, frames, points)
        for p in sim:  # the simulator writes DONE; deliver() writes it anew, last
            (p / "DONE").unlink(missing_ok=True)
        rows = []
        with local_postgres() as pg_url:
            for n in workers:
                rows.append(measure(n, sim, root / f"w{n}", pg_url, gap_s, concurrent_runs, idle_s, echo))
        echo("  the same runs, one plain `bore ingest` process each, in order")
        plain = _plain_ingest_s(sim, root, dict(os.environ))
        cli = statistics.median(plain)
        for r in rows:
            r["plain_ingest_median_s"] = round(cli, 1)
            r["done_to_queryable_over_plain_x"] = round(r["done_to_queryable_median_s"] / cli, 2)
            r["runs_per_min_over_plain_x"] = round(r["runs_per_min"] / (60.0 / cli), 2)
        print_table(rows)
        echo(f"plain `bore ingest`: {', '.join(f'{s:.1f}' for s in plain)} s (median {cli:.1f} s, "
             f"{60.0 / cli:.2f} runs/min one after another); DONE-to-queryable includes the inbox "
             f"sensor's interval (5 s) and the run queue's")
        return rows
    finally:
        shutil.rmtree(root, ignore_errors=True)


__all__ = ["ScanConfig", "deliver", "idle_cpu_percent", "measure", "run_live_bench", "wait_until"]
