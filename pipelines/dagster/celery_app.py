"""The Celery app the workers run: ``dagster-celery worker start -A pipelines.dagster.celery_app``
(or ``celery -A pipelines.dagster.celery_app worker``).

dagster_celery's own ``dagster_celery.app`` reads its broker from a generated config module; this one
takes the broker, the backend and the delivery settings from ``pipelines.settings``
(``BORE_CELERY_BROKER``, ``BORE_CELERY_BACKEND``, ``BORE_CELERY_VISIBILITY_TIMEOUT_S``) exactly as the
executor does (``pipelines.dagster.celery_jobs.executor_config``), so the two cannot disagree. The
code location is imported here, before Celery forks its pool processes, so that a step does not
pay the imports (dagster, numba, the project) when it starts.

**One Dagster instance per worker process.** ``execute_plan`` is dagster_celery's task of the same
name (``dagster_celery.tasks.create_task``, 0.29.27) with one change: it keeps the Dagster instance
of each instance ref for the life of the pool process, with pooled connections
(:func:`_instance`), where the upstream task builds a new instance per step, whose PostgreSQL
storages open a new connection for every query (``NullPool``). Measured with a profiler in the
worker (``bore bench campaign --workers 1 --runs 3``, 2026-12-24): the six steps of one run opened
451 connections, 2.6 s of the run's ~6.5 profiled worker-seconds; ``stored_run`` alone 118."""
from __future__ import annotations

import threading

from dagster import DagsterInstance
from dagster._core.definitions.reconstruct import ReconstructableJob
from dagster._core.events import EngineEventData
from dagster._core.execution.api import create_execution_plan, execute_plan_iterator
from dagster._grpc.types import ExecuteStepArgs
from dagster._serdes import serialize_value, unpack_value
from dagster_celery.config import TASK_EXECUTE_PLAN_NAME
from dagster_celery.core_execution_loop import DELEGATE_MARKER
from dagster_celery.executor import CeleryExecutor
from dagster_celery.make_app import make_app

from pipelines.settings import get_settings

from . import celery_definitions  # noqa: F401  (imported before the pool forks)
from .celery_jobs import executor_config

app = make_app(CeleryExecutor.for_cli(**executor_config(get_settings())).app_args())

#: the pooled connections of a worker's instance: no statement timeout (a step's queries are its
#: own), connections recycled after an hour (a PostgreSQL restart costs at most the queries that find
#: a dead connection until then: Dagster's webserver makes the same trade), and at most 4 more than
#: the one kept per storage when a step's threads ask at once
POOL = {"statement_timeout": 0, "pool_recycle": 3600, "max_overflow": 4}

_instances: dict[str, DagsterInstance] = {}
_instances_lock = threading.Lock()


def _instance(ref) -> DagsterInstance:
    """The Dagster instance of ``ref`` in this process, built once with pooled connections
    (:data:`POOL`). Built on the first step after Celery forked its pool process, so no connection is
    shared across processes."""
    key = serialize_value(ref)
    with _instances_lock:
        inst = _instances.get(key)
        if inst is None:
            inst = _instances[key] = DagsterInstance.from_ref(ref)
            inst.optimize_for_webserver(POOL["statement_timeout"], POOL["pool_recycle"], POOL["max_overflow"])
        return inst


@app.task(bind=True, name=TASK_EXECUTE_PLAN_NAME)
def execute_plan(self, execute_step_args_packed, executable_dict):
    """dagster_celery's ``execute_plan`` task (0.29.27) but for the instance (:func:`_instance`):
    execute the step keys of ``execute_step_args_packed`` in this process; return the serialized events."""
    args = unpack_value(execute_step_args_packed, as_type=ExecuteStepArgs)
    instance = _instance(args.instance_ref)
    recon_job = ReconstructableJob.from_dict(executable_dict)
    dagster_run = instance.get_run_by_id(args.run_id)
    if dagster_run is None:
        raise RuntimeError(f"Could not load run {args.run_id}")
    plan = create_execution_plan(recon_job, dagster_run.run_config, step_keys_to_execute=args.step_keys_to_execute,
                                 known_state=args.known_state)
    step_keys = ", ".join(args.step_keys_to_execute or [])
    events = [instance.report_engine_event(
        f"Executing steps {step_keys} in celery worker", dagster_run,
        EngineEventData({"step_keys": step_keys, "Celery worker": self.request.hostname}, marker_end=DELEGATE_MARKER),
        CeleryExecutor, step_key=plan.step_handle_for_single_step_plans().to_key())]
    events.extend(execute_plan_iterator(execution_plan=plan, job=recon_job, dagster_run=dagster_run, instance=instance,
                                        retry_mode=args.retry_mode, run_config=dagster_run.run_config))
    return [serialize_value(e) for e in events]
