"""The Celery deployment's run launcher: one Celery task per Dagster run (``pipelines.dagster.celery_jobs``).

Set in the instance's ``dagster.yaml`` (deploy/dagster.yaml; ``pipelines.dagster.celery_local`` for
the loopback deployment)::

    run_launcher:
      module: pipelines.dagster.celery_runs
      class: CeleryRunLauncher

It is dagster_celery's ``CeleryRunLauncher`` (0.29.27: ``execute_job`` tasks on the ``dagster``
queue, the task's id in the run's tag ``dagster-celery/task_id``), with two changes:

- **its broker, backend and delivery settings come from** ``pipelines.settings``
  (``BORE_CELERY_BROKER``, ``BORE_CELERY_BACKEND``, ``BORE_CELERY_VISIBILITY_TIMEOUT_S``), as the
  workers' app does (``celery_jobs.app_args``), unless the config names them;
- **the task is sent by name** (``execute_job``, ``resume_job``): upstream registers a new task
  object on its app at every launch (a ``DuplicateTaskNameWarning`` from the second run on);
- **terminating a run needs no broker**: the run is marked CANCELING in the instance, and the
  worker running it, which reads its run's status every second (``celery_app``), marks it
  CANCELED and kills its own pool process (Celery starts another); a run still in the queue is
  dropped by the worker that takes it. Upstream revokes the task through the
  broker, which the webserver (where a user clicks "Terminate") holds no password for in the compose
  deployment (docs/security.md).

The launcher itself is cheap: it sends one message (the daemon holds the broker's password for it).
"""
from __future__ import annotations

from typing import Any, Mapping, Optional

from dagster import Field, Noneable, StringSource
from dagster import _check as check
from dagster._core.launcher import LaunchRunContext, ResumeRunContext
from dagster._grpc.types import ExecuteRunArgs, ResumeRunArgs
from dagster._serdes import ConfigurableClassData, pack_value
from dagster_celery.config import TASK_EXECUTE_JOB_NAME, TASK_RESUME_JOB_NAME
from dagster_celery.launcher import CeleryRunLauncher as _UpstreamLauncher

from pipelines.settings import get_settings

from .celery_jobs import QUEUE, app_args


class CeleryRunLauncher(_UpstreamLauncher):
    """Runs as Celery tasks (module docstring)."""

    def __init__(self, inst_data: Optional[ConfigurableClassData] = None, broker: Optional[str] = None,
                 backend: Optional[str] = None):
        self._bore_config = {"broker": broker, "backend": backend}
        args = app_args(get_settings(), broker=broker, backend=backend)
        super().__init__(default_queue=QUEUE, broker=args["broker"], backend=args["backend"],
                         include=args["include"], config_source=args["config_source"], inst_data=inst_data)

    @classmethod
    def config_type(cls):
        return {"broker": Field(Noneable(StringSource), is_required=False, default_value=None,
                                description="The Celery broker (default: BORE_CELERY_BROKER)."),
                "backend": Field(Noneable(StringSource), is_required=False, default_value=None,
                                 description="The Celery result backend (default: BORE_CELERY_BACKEND).")}

    @classmethod
    def from_config_value(cls, inst_data: ConfigurableClassData, config_value: Mapping[str, Any]):
        return cls(inst_data=inst_data, **config_value)

    def _send(self, context, args_type, task_name: str) -> None:
        run = context.dagster_run
        args = args_type(job_origin=check.not_none(run.job_code_origin), run_id=run.run_id,
                         instance_ref=self._instance.get_ref(), set_exit_code_on_failure=True)
        signature = self.celery.signature(task_name, kwargs={"execute_job_args_packed": pack_value(args)},
                                          immutable=True)
        self._launch_celery_task_run(run=run, task_signature=signature, routing_key=task_name)

    def launch_run(self, context: LaunchRunContext) -> None:
        self._send(context, ExecuteRunArgs, TASK_EXECUTE_JOB_NAME)

    def resume_run(self, context: ResumeRunContext) -> None:
        self._send(context, ResumeRunArgs, TASK_RESUME_JOB_NAME)

    def terminate(self, run_id: str) -> bool:
        run = self._instance.get_run_by_id(run_id)
        if run is None or run.is_finished:
            return False
        self._instance.report_run_canceling(run, message="Canceling: the Celery worker running it stops it "
                                                         "(or drops it from the queue).")
        return True
