"""Where the per-run steps' results go between steps in the single-host code location
(``pipelines.dagster.definitions``).

``ingest_run_job`` runs its six steps in one process (the in-process executor), so the next step's
input is already in memory: pickling the validated run (its points: ~40 MB for 833 frames x 2,000
points) to ``$DAGSTER_HOME/storage`` and reading it back four times cost time, and those pickles
stayed there for ever (Dagster's default filesystem IO manager never removes them: 1,250 runs would
leave ~55 GB). :class:`RunMemoryIOManager` keeps a run's outputs in the process's memory; Dagster
builds the IO manager for each run, so they go with the run. A job whose executor runs steps in other processes
(``ingest_run_multiprocess_job``) gets Dagster's pickles under ``$DAGSTER_HOME/storage`` as before.

A re-execution of a run from a failed step (the UI's "re-execute from failure") finds no earlier
output in memory: it says so; re-execute the whole run (every step is idempotent; the jobs' automatic
retries do, ``jobs.WHOLE_RUN_RETRY``). The Celery deployment is the same: a worker executes a whole
run in its process (``pipelines.dagster.celery_jobs``).
"""
# no `from __future__ import annotations`: Dagster reads the resource annotations
import threading

import dagster as dg
from dagster._core.storage.fs_io_manager import PickledObjectFilesystemIOManager

IN_PROCESS = "in_process"


class RunMemoryIOManager(dg.IOManager):
    def __init__(self, base_dir: str):
        self._values: dict = {}
        self._lock = threading.Lock()
        self._files = PickledObjectFilesystemIOManager(base_dir=base_dir)

    @staticmethod
    def _key(context) -> tuple:
        return tuple(context.get_asset_identifier() if context.has_asset_key else context.get_identifier())

    @staticmethod
    def _in_process(context: dg.OutputContext) -> bool:
        try:
            return context.step_context.job_def.executor_def.name == IN_PROCESS
        except Exception:  # noqa: BLE001  (no step context: be safe, write the file)
            return False

    def handle_output(self, context: dg.OutputContext, obj) -> None:
        if not self._in_process(context):
            self._files.handle_output(context, obj)
            return
        with self._lock:  # this IO manager is built for one run: the key need not name it
            self._values[self._key(context)] = obj

    def load_input(self, context: dg.InputContext):
        key = self._key(context) if context.has_asset_key else tuple(context.upstream_output.get_identifier())
        with self._lock:
            if key in self._values:
                return self._values[key]
        try:
            return self._files.load_input(context)
        except (FileNotFoundError, OSError) as exc:
            raise dg.Failure(f"{key or context.asset_key}: the output of an earlier step is not in this process "
                             "(a run's steps hand on their results in memory): re-execute the whole run, not "
                             "from a failed step") from exc



@dg.io_manager(description="A run's outputs kept in memory between its in-process steps (pipelines/dagster/io.py).")
def run_memory_io_manager(init_context) -> RunMemoryIOManager:
    return RunMemoryIOManager(init_context.instance.storage_directory())
