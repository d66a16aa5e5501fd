"""The Celery app the workers run: ``dagster-celery worker start -A pipelines.dagster.celery_app``
(or ``celery -A pipelines.dagster.celery_app worker``).

A worker process executes **whole Dagster runs**, one at a time, each in-process as
``dagster api execute_run`` would (``pipelines.dagster.celery_jobs``). The app takes its broker,
backend and delivery settings from ``pipelines.settings`` exactly as the run launcher does
(``celery_jobs.app_args``), so the two cannot disagree. The code location is imported here, before
Celery forks its pool processes, so that a run does not pay the imports (dagster, numba, the
project) when it starts.

The tasks are dagster_celery's ``execute_job`` and ``resume_job`` (0.29.27, the names its
``CeleryRunLauncher`` sends) with these changes:

- **one Dagster instance per worker process** (:func:`_instance`, pooled connections), where
  upstream opens a new instance for every run, whose PostgreSQL storages open a new connection for
  every query (``NullPool``);
- **a redelivered run is resumed**: a worker killed mid-run leaves the run STARTED and its message
  unacknowledged; the worker that gets the message again resumes the run (every step again: the
  results in the dead worker's memory are gone), where upstream's ``execute_job`` would mark it
  failed ("started a new run worker while the run was already in state STARTED");
- **a run marked CANCELING is stopped** (:func:`_watch`: marked CANCELED and its pool process
  killed, which Celery replaces), or dropped if it had not started: the launcher's ``terminate``
  needs no broker (``celery_runs``). Not by an interrupt: Dagster turns an interrupt inside a step
  into a retry of the step when the asset has a retry policy (every asset here has one);
- **a dead worker's store-writer slot is freed** (:func:`free_dead_holders`). ``stored_run`` runs in
  the Dagster pool ``bore_store`` (one writer at a time); the slot is claimed in the worker, by the
  run. A worker killed inside ``stored_run`` keeps its slot claimed, and the runs that wait for it
  hold the other workers' processes, so its redelivered message would find no free worker: every
  run would wait for ever. Each running run writes a heartbeat (:data:`HEARTBEAT_KEY` in the
  instance's key-value table, every :data:`HEARTBEAT_S`), and frees the slot of a holder whose
  heartbeat is older than :data:`HEARTBEAT_TTL_S` (or that has ended). A numba kernel holds the
  GIL while it runs, so the heartbeat thread can be late by the longest kernel call (well under a
  second for 5,000 frames): the TTL leaves a wide margin. A holder wrongly taken for dead would let
  a second writer in; the store's own locks (the folder's ``flock``, the object store's leases)
  still keep the two apart;
- ``resume_job`` takes the keyword its launcher sends (``execute_job_args_packed``; upstream's task
  names it ``resume_job_args_packed``)."""
from __future__ import annotations

import logging
import os
import signal
import threading
import time

from dagster import DagsterInstance, DagsterRunStatus
from dagster._cli.api import _execute_run_command_body, _resume_run_command_body
from dagster._core.events import EngineEventData
from dagster._serdes import serialize_value, unpack_value
from dagster_celery.config import TASK_EXECUTE_JOB_NAME, TASK_RESUME_JOB_NAME
from dagster_celery.make_app import make_app

from pipelines.settings import get_settings

from . import celery_definitions  # noqa: F401  (imported before the pool forks)
from .celery_jobs import app_args
from .run_assets import stored_run

app = make_app(app_args(get_settings()))

#: the pooled connections of a worker's instance: no statement timeout (a run's queries are its
#: own), connections recycled after an hour (a PostgreSQL restart costs at most the queries that find
#: a dead connection until then: Dagster's webserver makes the same trade), and at most 4 more than
#: the one kept per storage when a run's threads ask at once
POOL = {"statement_timeout": 0, "pool_recycle": 3600, "max_overflow": 4}
CANCEL_POLL_S = 1.0  # how often a running run's status is read, for a terminate (one indexed query)
#: a running run's last sign of life (time.time(), s): a key of the instance's key-value table (one
#: upsert; a run tag would not do: Dagster rewrites a run's tags as a whole, and a heartbeat written
#: while the launcher adds its task id tag was lost)
HEARTBEAT_KEY = "bore/worker_heartbeat/{run_id}"
HEARTBEAT_S = 5.0
HEARTBEAT_TTL_S = 30.0
POOLS = (stored_run.op.pool,)  # the pools whose dead holders are freed
log = logging.getLogger("bore.celery")

_instances: dict[str, DagsterInstance] = {}
_instances_lock = threading.Lock()


def _instance(ref) -> DagsterInstance:
    """The Dagster instance of ``ref`` in this process, built once with pooled connections
    (:data:`POOL`). Built on the first run after Celery forked its pool process, so no connection is
    shared across processes."""
    key = serialize_value(ref)
    with _instances_lock:
        inst = _instances.get(key)
        if inst is None:
            inst = _instances[key] = DagsterInstance.from_ref(ref)
            inst.optimize_for_webserver(POOL["statement_timeout"], POOL["pool_recycle"], POOL["max_overflow"])
        return inst


def beat(instance: DagsterInstance, run_id: str, now: float) -> None:
    instance.run_storage.set_cursor_values({HEARTBEAT_KEY.format(run_id=run_id): f"{now:.3f}"})


def free_dead_holders(instance: DagsterInstance, run_id: str, now: float) -> list[tuple[str, str]]:
    """Free the slots of :data:`POOLS` held by runs (other than ``run_id``) that have ended or whose
    worker's heartbeat is older than :data:`HEARTBEAT_TTL_S`; the (run id, step) freed. A holder
    without a heartbeat (not run by a Celery worker) is left alone."""
    storage, freed = instance.event_log_storage, []
    for pool in POOLS:
        slots = [s for s in storage.get_concurrency_info(pool).claimed_slots if s.run_id != run_id]
        keys = {HEARTBEAT_KEY.format(run_id=s.run_id) for s in slots}
        beats = instance.run_storage.get_cursor_values(keys) if keys else {}
        for slot in slots:
            holder = instance.get_run_by_id(slot.run_id)
            beat_t = beats.get(HEARTBEAT_KEY.format(run_id=slot.run_id))
            alive = beat_t is None or now - float(beat_t) <= HEARTBEAT_TTL_S
            if holder is not None and not holder.is_finished and alive:
                continue
            storage.free_concurrency_slot_for_step(slot.run_id, slot.step_key)
            freed.append((slot.run_id, slot.step_key))
            if holder is not None and not holder.is_finished:
                instance.report_engine_event(
                    f"No heartbeat from its Celery worker for {now - float(beat_t):.0f} s: its slot in pool {pool} "
                    f"({slot.step_key}) was freed for the runs waiting for it; the run resumes when its message "
                    "is redelivered to a worker.", holder)
    return freed


def _watch(instance: DagsterInstance, run_id: str, worker: str, done: threading.Event) -> None:
    """While the run executes: its heartbeat and the dead holders' slots every :data:`HEARTBEAT_S`;
    its status every :data:`CANCEL_POLL_S`. Once it is CANCELING (a terminate), the run is marked
    CANCELED and this pool process killed: the run stops where it is (the store's writes are atomic;
    the catalog marks the attempt interrupted), Celery starts a new pool process and puts the message
    back (``task_reject_on_worker_lost``), and the worker that takes it finds the run ended."""
    next_beat = 0.0
    while True:
        now = time.time()
        if now >= next_beat:
            next_beat = now + HEARTBEAT_S
            try:
                beat(instance, run_id, now)
                free_dead_holders(instance, run_id, now)
            except Exception:  # noqa: BLE001  (a database hiccup: try again at the next beat)
                log.exception("heartbeat of run %s", run_id)
        if done.wait(CANCEL_POLL_S):
            return
        run = instance.get_run_by_id(run_id)
        if run is None or run.is_finished:
            return
        if run.status == DagsterRunStatus.CANCELING:
            instance.report_run_canceled(run, message=f"Terminated: Celery worker {worker} killed the process "
                                                      f"executing it (pid {os.getpid()}); the worker starts another.")
            os.kill(os.getpid(), signal.SIGKILL)


def execute_run(task, packed: str, resume: bool = False) -> int:
    """Execute (or resume) the run of ``packed`` (``ExecuteRunArgs``/``ResumeRunArgs``) in this process."""
    args = unpack_value(packed)
    instance = _instance(args.instance_ref)
    run = instance.get_run_by_id(args.run_id)
    if run is None:
        raise RuntimeError(f"Could not load run {args.run_id}")
    worker = task.request.hostname
    if run.is_finished:  # a late redelivery of a run that ended
        instance.report_engine_event(f"Celery worker {worker}: the run had ended ({run.status.value}); nothing to do.", run)
        return 0
    if run.status == DagsterRunStatus.CANCELING:
        instance.report_run_canceled(run, message=f"Canceled before it started (Celery worker {worker}).")
        return 0
    resume = resume or run.status == DagsterRunStatus.STARTED
    instance.report_engine_event(
        f"{'Resuming' if resume else 'Executing'} the run in celery worker {worker}", run,
        EngineEventData({"Celery worker": worker, "Celery task id": task.request.id, "pid": os.getpid(),
                         "resumed": resume}))
    done = threading.Event()
    watcher = threading.Thread(target=_watch, args=(instance, run.run_id, worker, done), daemon=True,
                               name="bore-run-watch")
    watcher.start()
    try:
        body = _resume_run_command_body if resume else _execute_run_command_body
        return body(run.run_id, instance, lambda event: None, set_exit_code_on_failure=False)
    finally:
        done.set()
        watcher.join()


@app.task(bind=True, name=TASK_EXECUTE_JOB_NAME)
def execute_job(self, execute_job_args_packed) -> int:
    return execute_run(self, execute_job_args_packed)


@app.task(bind=True, name=TASK_RESUME_JOB_NAME)
def resume_job(self, execute_job_args_packed=None, resume_job_args_packed=None) -> int:
    return execute_run(self, execute_job_args_packed or resume_job_args_packed, resume=True)
