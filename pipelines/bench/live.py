"""``bore bench live``: the deployment on loopback as the range runs it, driven only by its sensors.

Per deployment and worker count: ``local`` is the single-host deployment as ``make dagster`` starts
it (``python -m pipelines.dagster.local``: the UI, the daemon and one code server) over
``pipelines/dagster/dagster-dev.yaml`` (the warm run launcher with N workers; one warm-up run
first, reported apart, since the workers start on the first launch); ``dev`` is the same under
``dagster dev -m pipelines.dagster.definitions`` (what ``make dagster`` ran until 2026-12-25);
``celery`` is ``pipelines.dagster.celery_local``'s redis-server and PostgreSQL on 127.0.0.1, N Celery
workers (docker-compose.yml's worker command, one run at a time each) and ``dagster-daemon run -m
pipelines.dagster.celery_definitions`` (the sensors, the run queue of ``max_concurrent_runs`` runs,
the Celery run launcher: every run one task, executed whole by a worker). A campaign is then dropped into the inbox as the trolley delivers it (every file
first, ``DONE`` last), one run every ``--gap-s`` seconds, and nothing else is done: the inbox sensor
requests the runs, the run queue launches them, the fleet sensor refreshes the launchers once the
burst is stored. Measured per run: DONE (the file's mtime) to queryable (the catalog's
``finished_at``, written once the run is in the store's views). Then the same runs, one plain
``bore ingest`` process each, timed in the same sitting, and the ratios.

Idle CPU: after the campaign, the CPU seconds the deployment's process tree used over ``idle_s``
seconds, as % of one core (``/proc/PID/stat``), with each process's share.

:func:`deliver` and :func:`wait_until` are what ``tests/test_daemon_celery.py`` and
``tests/test_warm_launcher.py`` drive the daemon with.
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
from .targets import BENCH_TARGETS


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


def _name(pid: int) -> str:
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    words = [a.decode(errors="replace").rsplit("/", 1)[-1] for a in args if a]
    return " ".join(words[:4])


def idle_cpu_percent(pid: int, idle_s: float = 60.0, per_process: dict | None = None) -> float:
    """CPU of ``pid``'s process tree over ``idle_s`` seconds, % of one core (processes that exist at
    both ends; none is expected to come or go while idle). ``per_process``: filled with each
    process's share (its command line's first words -> %)."""
    pids = _tree(pid)
    before, t0 = {p: _cpu_s([p]) for p in pids}, time.monotonic()
    time.sleep(idle_s)
    dt = time.monotonic() - t0
    # a process gone meanwhile (its CPU no longer readable) is left out
    used = {p: _cpu_s([p]) - before[p] for p in pids if Path(f"/proc/{p}").exists()}
    if per_process is not None:
        for p, u in used.items():
            per_process[f"{p} {_name(p)}"] = round(100.0 * u / dt, 1)
    return 100.0 * sum(max(u, 0.0) for u in used.values()) / dt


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


def measure_celery(n_workers: int, sim: list[Path], root: Path, pg_url: str, gap_s: float, concurrent_runs: int,
                   idle_s: float, echo: Callable[[str], None]) -> dict:
    """One campaign through the daemon and ``n_workers`` Celery workers; the figures of one row."""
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
        wait_until("the daemon's sensors", lambda: _sensor_ticked(instance, "inbox_sensor"), 300, alive=alive)
        echo(f"  daemon + {n_workers} Celery worker(s): {len(sim)} runs, one every {gap_s:g} s")
        cat = Catalog(cl.env["BORE_CATALOG_URL"])
        row = {"deployment": "daemon + celery", "workers": n_workers,
               **_measure_campaign(sim, inbox, cat, instance, gap_s, alive)}
        time.sleep(10.0)  # let the last run's process exit
        parts: dict = {}
        row["idle_cpu_pct"] = round(idle_cpu_percent(daemon.popen.pid, idle_s, parts), 1)
        echo(f"  daemon idle CPU by process (% of a core over {idle_s:g} s): {parts}")
        cat.close()
        instance.dispose()
    return row


def _sensor_ticked(instance, sensor: str) -> bool:
    """The sensor has been evaluated at least once (the daemon is up and has loaded the code)."""
    for st in instance.all_instigator_state():
        if st.name == sensor:
            return bool(instance.get_ticks(st.instigator_origin_id, st.selector_id, limit=1))
    return False


def _measure_campaign(sim: list[Path], inbox: Path, catalog, instance, gap_s: float, alive) -> dict:
    """Drop the runs (one every ``gap_s`` s), wait until all are queryable and the fleet sensor's
    refresh after the last one ended; the figures of one row."""
    import dagster as dg

    done_t = {}
    for p in sim:
        dst = deliver(p, inbox)
        done_t[p.name] = (dst / "DONE").stat().st_mtime
        time.sleep(gap_s)

    def all_ingested():
        rows = {r["run_id"]: r for r in catalog.runs() if r["run_id"] in done_t}
        failed = [k for k, r in rows.items() if r["status"] == "failed"]
        if failed:
            raise RuntimeError(f"runs failed: {[rows[k]['reason'] for k in failed]}")
        return rows if len(rows) == len(sim) and all(r["status"] == "ingested" for r in rows.values()) else None

    rows = wait_until("every run queryable", all_ingested, 300 + 120 * len(sim), alive=alive)
    last_stored = max(r["finished_at"].timestamp() for r in rows.values())

    def fleet_done():
        recs = instance.get_run_records(dg.RunsFilter(job_name="fleet_job", statuses=[dg.DagsterRunStatus.SUCCESS]))
        return [r for r in recs if r.start_time and r.start_time >= last_stored - 1] or None

    fleet = wait_until("the fleet sensor's refresh", fleet_done, 300, alive=alive)
    lag = [rows[k]["finished_at"].timestamp() - done_t[k] for k in done_t]
    span = max(rows[k]["finished_at"].timestamp() for k in done_t) - min(done_t.values())
    return {"runs": len(sim), "done_to_queryable_median_s": round(statistics.median(lag), 1),
            "done_to_queryable_max_s": round(max(lag), 1), "runs_per_min": round(len(sim) / span * 60, 2),
            "fleet_job_s": round(min(r.end_time - r.start_time for r in fleet), 1),
            "stored_to_refreshed_s": round(min(r.end_time for r in fleet) - last_stored, 1)}


#: ``make dagster``'s arguments to the project's Python (the Makefile's ``dagster`` recipe; a test holds
#: the two equal): the UI, the daemon and one code server, without ``dagster dev``'s proxy
#: (``pipelines/dagster/local.py``, docs/deployment.md#make-dagster-warm-runs-and-idle-cost)
MAKE_DAGSTER_ARGS = ("-m", "pipelines.dagster.local")
#: ``dagster dev`` as ``make dagster`` ran it until 2026-12-25 (``--deployment dev``, for comparison). Not
#: ``--use-legacy-code-server-behavior`` (a code server each for the daemon and the webserver): the
#: daemon then starts its code server afresh every 60 s (``RELOAD_WORKSPACE_INTERVAL``).
DAGSTER_DEV_ARGS = ("dev", "-m", "pipelines.dagster.definitions")
#: the single-host deployments this bench starts, by ``--deployment`` name: their label
SINGLE_HOST = {"local": "make dagster", "dev": "dagster dev"}


def _single_host_command(kind: str) -> list[str]:
    """The command of ``kind`` (:data:`SINGLE_HOST`) before its ``-h HOST -p PORT``."""
    from pipelines.dagster.celery_local import BIN

    if kind == "dev":
        return [str(BIN / "dagster"), *DAGSTER_DEV_ARGS]
    return [sys.executable, *MAKE_DAGSTER_ARGS]


def start_dagster_dev(env: dict, root: Path, port: int, grace_s: float = 20.0, kind: str = "local"):
    """The single-host deployment ``kind`` (:data:`SINGLE_HOST`: ``local``, what ``make dagster`` runs;
    ``dev``, ``dagster dev``) on 127.0.0.1:``port`` (log ``root/dev.log``), returned once its UI
    answers: ``(process, alive)``, ``alive`` the check for ``wait_until``; the caller stops the
    process (``process.stop``: its process group). It is stopped here when it never comes up."""
    import urllib.request

    from pipelines.dagster.celery_local import Process

    label = SINGLE_HOST[kind]
    dev = Process(label, [*_single_host_command(kind), "-h", "127.0.0.1", "-p", str(port)], env, root, root / "dev.log")
    alive = lambda: None if dev.alive() else f"{label} died: {dev.tail()}"  # noqa: E731

    def up():
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/server_info", timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    try:
        wait_until(f"{label}'s UI", up, 300, poll_s=1.0, alive=alive)
    except BaseException:
        dev.stop(grace_s=grace_s)
        raise
    return dev, alive


def measure_dev(n_workers: int, sim: list[Path], warm_run: Path, root: Path, gap_s: float, idle_s: float,
                echo: Callable[[str], None], kind: str = "local") -> dict:
    """The single-host deployment ``kind`` (``local``: as ``make dagster`` starts it; ``dev``: ``dagster
    dev``), over pipelines/dagster/dagster-dev.yaml (the warm run launcher with ``n_workers`` workers;
    SQLite instance, folder store, SQLite catalog). One warm-up
    run first (the workers start and load on the first launch; its latency is reported apart), then
    the campaign; then its idle CPU."""
    import dagster as dg

    from pipelines.dagster.celery_local import ROOT, free_port
    from storage.catalog import Catalog
    from storage.store import Store

    home, inbox, store = root / "home", root / "inbox", root / "store"
    for d in (home, inbox):
        d.mkdir(parents=True)
    yaml = (ROOT / "pipelines" / "dagster" / "dagster-dev.yaml").read_text()
    (home / "dagster.yaml").write_text(yaml.replace("workers: 1", f"workers: {int(n_workers)}"))
    Store(store)
    port = free_port()
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("BORE_")}, "DAGSTER_HOME": str(home),
           "BORE_STORE": str(store), "BORE_INBOX": str(inbox),
           "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
    dev, alive = start_dagster_dev(env, root, port, kind=kind)
    label = SINGLE_HOST[kind]
    try:
        instance = dg.DagsterInstance.from_config(str(home))
        cat = Catalog(None, store_root=store)
        wait_until("the daemon's sensors", lambda: _sensor_ticked(instance, "inbox_sensor"), 300, alive=alive)
        echo(f"  {label}, {n_workers} warm worker(s): one warm-up run, then {len(sim)} runs, one every {gap_s:g} s")
        warm = _measure_campaign([warm_run], inbox, cat, instance, 0.0, alive)
        row = {"deployment": label, "workers": n_workers, **_measure_campaign(sim, inbox, cat, instance, gap_s, alive),
               "first_run_after_start_s": warm["done_to_queryable_max_s"]}
        time.sleep(10.0)
        parts: dict = {}
        row["idle_cpu_pct"] = round(idle_cpu_percent(dev.popen.pid, idle_s, parts), 1)
        echo(f"  idle CPU by process (% of a core over {idle_s:g} s): {parts}")
        cat.close()
        instance.dispose()
        return row
    finally:
        dev.stop(grace_s=20)


def run_live_bench(deployments: list[str], workers: list[int], runs: int, frames: int, points: int, gap_s: float,
                   concurrent_runs: int, idle_s: float, echo: Callable[[str], None],
                   print_table: Callable[[list[dict]], None]) -> list[dict]:
    """Every deployment and worker count's row, then the plain CLI over the same runs and the ratios."""
    from pipelines.dagster.celery_local import local_postgres, unavailable

    if "celery" in deployments:
        why = unavailable()
        if why:
            raise RuntimeError(f"cannot start a loopback Celery deployment: {why} (--deployment local runs without)")
    root = Path(tempfile.mkdtemp(prefix="bore-live-"))
    t_start = time.monotonic()
    try:
        echo(f"simulating {runs} runs of {frames} frames x {points} points (and one warm-up run)")
        sim = _campaign(root / "sim", runs, frames, points)
        from sensors.campaign import simulate_campaign

        (warm_run,) = simulate_campaign(root / "warm", "W00", shots=(0,), scan=ScanConfig(n_frames=frames, points_per_frame=points),
                                        seed=99)
        rows = []
        for kind in SINGLE_HOST:
            if kind in deployments:
                for n in workers:
                    rows.append(measure_dev(n, sim, warm_run, root / f"{kind}-w{n}", gap_s, idle_s, echo, kind))
        if "celery" in deployments:
            with local_postgres() as pg_url:
                for n in workers:
                    rows.append(measure_celery(n, sim, root / f"celery-w{n}", pg_url, gap_s, concurrent_runs, idle_s, echo))
        echo("  the same runs, one plain `bore ingest` process each, in order (same sitting)")
        plain = _plain_ingest_s(sim, root, dict(os.environ))
        cli = statistics.median(plain)
        tick = _inbox_interval_s()
        for r in rows:
            r["plain_ingest_median_s"] = round(cli, 1)
            r["done_to_queryable_over_plain_x"] = round(r["done_to_queryable_median_s"] / cli, 2)
            # issue 22's target for DONE to queryable: its ratio to the plain ingest, plus the inbox's interval
            r["allowance_s"] = round(BENCH_TARGETS["live_done_to_queryable_over_plain_x"].limit * cli + tick, 1)
            r["runs_per_min_over_plain_x"] = round(r["runs_per_min"] / (60.0 / cli), 2)
        print_table(rows)
        echo(f"plain `bore ingest` per run: {', '.join(f'{s:.1f}' for s in plain)} s (median {cli:.1f} s, "
             f"{60.0 / cli:.2f} runs/min one after another). DONE-to-queryable includes the inbox sensor's "
             f"interval ({tick} s, so {tick / 2:g} s on average) and, with Celery, "
             f"the run queue's dequeue interval (make dagster has no run queue but its warm workers'). "
             f"Target: <= 1.3x plain + the sensor interval (allowance_s), median and max; idle <= 5 % of a "
             f"core. The bench took {(time.monotonic() - t_start) / 60:.1f} min.")
        return rows
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _inbox_interval_s() -> int:
    """How often the inbox sensor looks (``sensors.INBOX_TICK_S``: its minimum interval is a second
    less, for the sensor daemon's 5-s loop)."""
    from pipelines.dagster.sensors import INBOX_TICK_S

    return INBOX_TICK_S


def dagster_dev_idle(instance_yaml: str | None, idle_s: float = 60.0, settle_s: float = 30.0,
                     echo: Callable[[str], None] = lambda m: None, kind: str = "local") -> dict:
    """The single-host deployment ``kind`` (``local``: as ``make dagster`` starts it; ``dev``: ``dagster
    dev -m pipelines.dagster.definitions``) in a fresh home, store and inbox (``instance_yaml``: its
    dagster.yaml, None: Dagster's defaults), left alone: seconds to the UI answering, then the CPU
    its process tree (webserver, daemon, code servers) uses over ``idle_s`` s after ``settle_s`` s,
    as % of one core."""
    from pipelines.dagster.celery_local import ROOT, free_port

    root = Path(tempfile.mkdtemp(prefix="bore-dev-idle-"))
    try:
        home, inbox = root / "home", root / "inbox"
        home.mkdir()
        inbox.mkdir()
        if instance_yaml is not None:
            (home / "dagster.yaml").write_text(instance_yaml)
        port = free_port()
        env = {**os.environ, "DAGSTER_HOME": str(home), "BORE_STORE": str(root / "store"), "BORE_INBOX": str(inbox),
               "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)}
        env.pop("BORE_CATALOG_URL", None)
        t0 = time.monotonic()
        p, _ = start_dagster_dev(env, root, port, grace_s=15, kind=kind)
        try:
            start_s = time.monotonic() - t0
            echo(f"  {SINGLE_HOST[kind]} up in {start_s:.1f} s; settling {settle_s:g} s, then {idle_s:g} s idle")
            time.sleep(settle_s)
            parts: dict = {}
            pct = idle_cpu_percent(p.popen.pid, idle_s, parts)
            return {"ui_up_s": round(start_s, 1), "idle_cpu_pct": round(pct, 1), "per_process_pct": parts}
        finally:
            p.stop(grace_s=15)
    finally:
        shutil.rmtree(root, ignore_errors=True)
