"""A run launcher that hands runs to long-lived, warm worker processes (``dagster dev``, ``make dagster``).

Dagster's ``DefaultRunLauncher`` asks the code server to start one ``dagster api execute_run``
process per run: every run pays Python's start, the imports (dagster, numpy, pyarrow, DuckDB,
SQLAlchemy, numba), the code location's load, numba's first-kernel load and the catalog's open and
migration check, seconds of CPU before the run's own work. :class:`WarmRunLauncher` instead drops the
run's id into a queue folder (``$DAGSTER_HOME/warm/pending``) and ``workers`` long-lived processes
(``python -m pipelines.dagster.warm``), started by the launcher on first use and each warmed once
(the modules imported, the kernels loaded by a small simulated run processed in memory), take runs from it one at a time
and execute each in-process exactly as ``dagster api execute_run`` does
(``dagster._cli.api._execute_run_command_body``: the same engine events, the same run status
handling, in dagster 1.13.27). With the in-process executor of ``ingest_run_job`` the run's steps
share that process, so a run costs its own work plus Dagster's event writes.

Set in ``$DAGSTER_HOME/dagster.yaml`` (``pipelines/dagster/dagster-dev.yaml``, which ``make dagster``
installs)::

    run_launcher:
      module: pipelines.dagster.warm
      class: WarmRunLauncher
      config: {workers: 1}

Queue semantics: a worker claims a run by renaming its file into ``claimed/<worker>/`` (atomic on one
file system, so two workers never take the same run); a worker that dies mid-run leaves its claim,
and the run is marked failed by the next worker start (the launcher starts a replacement). Workers
exit when the process that started them (the daemon, or the webserver) is gone. One host only: the
queue is a folder, and the workers run on the launcher's machine (the Celery deployment is the
multi-host one). ``terminate`` cancels a queued run, or kills the worker that runs it (the launcher
starts another on the next launch).

The queue folder is the run queue: ``dagster-dev.yaml`` pairs this launcher with Dagster's
``DefaultRunCoordinator``, so a run is launched where it is requested, a sensor's in the daemon and
one from the UI in the webserver, and both processes hand their runs to the same workers (found by
their pid files, started under a lock).
"""
from __future__ import annotations

import argparse
import fcntl
import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Mapping, Optional

from dagster import Field, IntSource, Noneable, StringSource
from dagster._core.launcher.base import LaunchRunContext, RunLauncher
from dagster._serdes import ConfigurableClass, ConfigurableClassData

POLL_S = 0.2  # a worker's look at the queue (one listdir: no measurable CPU)
log = logging.getLogger("bore.warm")


def queue_root(home: str | os.PathLike) -> Path:
    return Path(home) / "warm"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a reused pid of another program is not our worker
        return b"pipelines.dagster.warm" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return True


class WarmRunLauncher(RunLauncher, ConfigurableClass):
    """Runs are handed to ``workers`` warm processes through ``$DAGSTER_HOME/warm`` (module docstring)."""

    def __init__(self, inst_data: Optional[ConfigurableClassData] = None, workers: int = 1,
                 queue_dir: Optional[str] = None):
        self._inst_data = inst_data
        self.workers = max(1, int(workers))
        self._queue_dir = queue_dir
        super().__init__()

    @property
    def inst_data(self):
        return self._inst_data

    @classmethod
    def config_type(cls):
        return {"workers": Field(IntSource, is_required=False, default_value=1,
                                 description="Warm worker processes (runs at once)."),
                "queue_dir": Field(Noneable(StringSource), is_required=False, default_value=None,
                                   description="The queue folder (default $DAGSTER_HOME/warm).")}

    @classmethod
    def from_config_value(cls, inst_data: ConfigurableClassData, config_value: Mapping[str, Any]):
        return cls(inst_data=inst_data, **config_value)

    # ------------------------------------------------------------------ where
    @property
    def root(self) -> Path:
        if self._queue_dir:
            return Path(self._queue_dir)
        return queue_root(self._instance.root_directory)

    def _dirs(self) -> tuple[Path, Path]:
        pending, claimed = self.root / "pending", self.root / "claimed"
        pending.mkdir(parents=True, exist_ok=True)
        claimed.mkdir(parents=True, exist_ok=True)
        return pending, claimed

    # ------------------------------------------------------------------ RunLauncher
    def launch_run(self, context: LaunchRunContext) -> None:
        run = context.dagster_run
        pending, _ = self._dirs()
        self.ensure_workers()
        tmp = pending / f".{run.run_id}.tmp"
        tmp.write_text(json.dumps({"run_id": run.run_id}))
        tmp.rename(pending / f"{time.time_ns():020d}-{run.run_id}")
        self._instance.report_engine_event(f"Handed to a warm run worker ({self.root}).", run, cls=self.__class__)

    def ensure_workers(self) -> list[int]:
        """Start the workers that are not running (pid files ``w<i>.pid``); their pids. Under a lock
        (``workers.lock``): the daemon (a sensor's run) and the webserver (a run launched in the UI)
        both launch, and two launches at once must not both start a worker ``w1``."""
        self._dirs()
        with open(self.root / "workers.lock", "a") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            return self._start_missing()

    def _start_missing(self) -> list[int]:
        pids = []
        for i in range(self.workers):
            name, pidfile = f"w{i + 1}", self.root / f"w{i + 1}.pid"
            try:
                pid = int(pidfile.read_text())
            except (OSError, ValueError):
                pid = 0
            if not pid or not _alive(pid):
                logf = open(self.root / f"{name}.log", "ab")
                p = subprocess.Popen([sys.executable, "-m", "pipelines.dagster.warm", "--root", str(self.root),
                                      "--name", name, "--parent", str(os.getpid())],
                                     stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     env={**os.environ, "DAGSTER_HOME": str(self._instance.root_directory)})
                logf.close()
                pidfile.write_text(str(p.pid))
                pid = p.pid
            pids.append(pid)
        return pids

    def _claimed_by(self, run_id: str) -> Optional[str]:
        _, claimed = self._dirs()
        for f in claimed.glob(f"*/*-{run_id}"):
            return f.parent.name
        return None

    def terminate(self, run_id: str) -> bool:
        run = self._instance.get_run_by_id(run_id)
        if not run or run.is_finished:
            return False
        pending, _ = self._dirs()
        for f in pending.glob(f"*-{run_id}"):
            f.unlink(missing_ok=True)
            self._instance.report_run_canceled(run, message="Canceled before a warm worker took it.")
            return True
        worker = self._claimed_by(run_id)
        if worker is None:
            return False
        self._instance.report_run_canceling(run)
        try:
            pid = int((self.root / f"{worker}.pid").read_text())
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        except (OSError, ValueError):
            pass
        for f in (self.root / "claimed" / worker).glob(f"*-{run_id}"):
            f.unlink(missing_ok=True)
        self._instance.report_run_canceled(run, message=f"The warm worker {worker} running it was killed.")
        return True

    @property
    def supports_check_run_worker_health(self) -> bool:
        return False


# ---------------------------------------------------------------------- the worker
def warm_up() -> float:
    """Import what a run needs and load the kernels (a tiny simulated run, processed in memory, not
    stored); returns the seconds it took. Best effort: a failure only costs the first run its load."""
    t0 = time.perf_counter()
    try:
        from pipelines import processing, service
        from pipelines.config import PipelineConfig
        from sensors.campaign import simulate_campaign
        from sensors.simulator import ScanConfig
        import pipelines.dagster.definitions  # noqa: F401  (the code location, as runs reconstruct it)
        import storage.catalog  # noqa: F401

        with tempfile.TemporaryDirectory(prefix="bore-warm-") as d:
            # a real run's point density (the kernels' paths depend on it), few frames
            (path,) = simulate_campaign(Path(d), "WARMUP", shots=(0,), scan=ScanConfig(n_frames=60),
                                        seed=0, bore_length_mm=1000.0)
            config = PipelineConfig()
            processing.process_run(service.validate(path, config), config)
    except Exception as exc:  # noqa: BLE001
        log.warning("warm-up incomplete: %s: %s", type(exc).__name__, exc)
    return time.perf_counter() - t0


def _fail_orphans(instance, claimed: Path) -> None:
    """Runs a dead worker of this name had claimed: failed (their process is gone)."""
    for f in sorted(claimed.glob("*")):
        run_id = f.name.split("-", 1)[1]
        run = instance.get_run_by_id(run_id)
        if run is not None and not run.is_finished:
            instance.report_run_failed(run, message="Its warm run worker died while running it.")
        f.unlink(missing_ok=True)


def serve(root: Path, name: str, parent: int) -> None:
    from dagster import DagsterInstance
    from dagster._cli.api import _execute_run_command_body

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    pending, claimed = root / "pending", root / "claimed" / name
    claimed.mkdir(parents=True, exist_ok=True)
    instance = DagsterInstance.get()
    _fail_orphans(instance, claimed)
    log.info("%s warm in %.1f s", name, warm_up())
    while os.getppid() == parent:
        files = sorted(f for f in pending.iterdir() if not f.name.startswith("."))
        if not files:
            time.sleep(POLL_S)
            continue
        mine = claimed / files[0].name
        try:
            files[0].rename(mine)  # atomic: one worker wins
        except FileNotFoundError:
            continue
        run_id = json.loads(mine.read_text())["run_id"]
        t0 = time.perf_counter()
        try:
            _execute_run_command_body(run_id, instance, lambda event: None, set_exit_code_on_failure=False)
        except Exception:  # noqa: BLE001  (recorded in the run's event log; the worker lives on)
            log.exception("run %s", run_id)
        finally:
            mine.unlink(missing_ok=True)
        log.info("run %s done in %.1f s", run_id, time.perf_counter() - t0)


def main(argv: Optional[list[str]] = None) -> None:
    ap = argparse.ArgumentParser(description="A warm Dagster run worker (started by WarmRunLauncher).")
    ap.add_argument("--root", required=True)
    ap.add_argument("--name", required=True)
    ap.add_argument("--parent", type=int, required=True)
    a = ap.parse_args(argv)
    serve(Path(a.root), a.name, a.parent)


if __name__ == "__main__":
    main()
