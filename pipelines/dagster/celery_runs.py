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
- **nothing is kept in the result backend** (``ignore_result``): nothing reads a run's task result
  (a run's outcome is in Dagster's event log), and a launch does not subscribe to the backend for
  it, so a launcher whose broker is unreachable fails at once (in ~1 s, where the backend's
  reconnection took 19 s), with an error naming the setting;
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
from dagster._core.errors import DagsterLaunchFailedError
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
                                          immutable=True, options={"ignore_result": True})
        try:
            self._launch_celery_task_run(run=run, task_signature=signature, routing_key=task_name)
        except Exception as exc:  # noqa: BLE001  (kombu's connection errors have no common base)
            from kombu.utils.url import maybe_sanitize_url

            raise DagsterLaunchFailedError(
                f"run {run.run_id} could not be sent to the Celery workers through the broker "
                f"{maybe_sanitize_url(self.broker)} (BORE_CELERY_BROKER, or the launcher's broker: in "
                f"dagster.yaml): {type(exc).__name__}: {exc}") from exc

    def launch_run(self, context: LaunchRunContext) -> None:
        self._send(context, ExecuteRunArgs, TASK_EXECUTE_JOB_NAME)

    def resume_run(self, context: ResumeRunContext) -> None:
        self._send(context, ResumeRunArgs, TASK_RESUME_JOB_NAME)

    @property
    def supports_check_run_worker_health(self) -> bool:
        # upstream reads the task's state in the result backend, where nothing is kept (ignore_result)
        return False

    def terminate(self, run_id: str) -> bool:
        run = self._instance.get_run_by_id(run_id)
        if run is None or run.is_finished:
            return False
        self._instance.report_run_canceling(run, message="Canceling: the Celery worker running it stops it "
                                                         "(or drops it from the queue).")
        return True
