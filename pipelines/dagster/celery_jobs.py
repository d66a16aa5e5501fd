"""The Celery deployment (``pip install '.[distributed]'``): what the run launcher and the workers
share, and why each delivery setting is here.

**One Celery task per Dagster run.** The instance's run launcher
(:class:`pipelines.dagster.celery_runs.CeleryRunLauncher`, dagster_celery's, configured from the
settings) sends a run's id to the queue; a worker (``pipelines.dagster.celery_app``: long-lived
processes, one run at a time each, the libraries and kernels loaded once) executes the whole run in
its own process as ``dagster api execute_run`` would, with the jobs' in-process executor. The steps
hand their results on in memory (``pipelines.dagster.io``): nothing is pickled between steps, and no
process is started per run. (Until 2026-12-25 every step was a task of
``dagster_celery.celery_executor``, orchestrated by a ``dagster api execute_run`` process per run:
a process start per run and Dagster's own work per step; docs/benchmarks.md, Celery campaign.)

What makes it safe to lose a worker:

- ``task_acks_late``: a worker acknowledges a run's message only after the run returned, so a
  worker killed mid-run (``kill -9``, a lost machine) leaves the message unacknowledged in the
  broker. Redis gives an unacknowledged message to another worker once it has been out for the
  **visibility timeout** (``broker_transport_options.visibility_timeout``,
  ``BORE_CELERY_VISIBILITY_TIMEOUT_S``; every worker sweeps for such messages every 5 s, set here:
  kombu's default sweep is every 100 s). It must exceed the longest run (a worker that is only
  slow would see its run handed out a second time), hence 900 s by default: a 5,000-frame run takes
  ~10 s. Without acks_late the message is acknowledged on receipt and a killed worker's run is lost.
- The worker that receives a redelivered message finds the run STARTED and **resumes** it
  (Dagster's resume path, as ``dagster api resume_run``): every step again from the start, since
  the dead worker's results in memory went with it. Every step is idempotent (``stored_run``
  replaces the run atomically), so a run executed twice leaves one run.
- ``task_reject_on_worker_lost``: when only the worker's pool process dies (the OOM killer) and the
  worker itself lives on, the message is put back at once instead of failing the run.
- ``worker_prefetch_multiplier = 1``: a worker holds one message per pool process, so runs spread
  over the workers instead of queueing behind a busy one.
- Dagster's own ``RetryPolicy`` (every asset: 2 retries) covers exceptions raised in a step, in the
  worker's process.

The store's one-writer rule across workers: the folder store's ``flock`` (every process on one
host) and the Dagster pool ``bore_store`` of ``stored_run`` (limit 1: the worker claims the slot in
the instance's database before the step, across hosts).
"""
from __future__ import annotations

from dagster_celery.defaults import broker_transport_options as _TRANSPORT_OPTIONS

from pipelines.settings import Settings

QUEUE = "dagster"  # dagster_celery's queue: what `dagster-celery worker start` listens on


def celery_app_config(settings: Settings) -> dict:
    """The Celery settings the launcher and the workers share (``config_source``)."""
    return {
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "task_default_queue": QUEUE,
        "broker_transport_options": {**_TRANSPORT_OPTIONS,
                                     "visibility_timeout": float(settings.celery_visibility_timeout_s),
                                     # sweep for abandoned messages every 5 s (kombu's default: every
                                     # 10th 10-s tick, i.e. 100 s)
                                     "unacked_restore_interval": 5, "unacked_restore_throttle": 1,
                                     # a worker killed during a sweep holds its mutex this long
                                     "unacked_mutex_expire": 30},
        "result_expires": 7 * 24 * 3600,
        "broker_connection_retry_on_startup": True,
    }


def app_args(settings: Settings, broker: str | None = None, backend: str | None = None) -> dict:
    """``dagster_celery.make_app``'s arguments (broker, backend, include, config_source): the
    launcher's and the workers' app, from one place so the two cannot disagree."""
    return {"broker": broker or settings.celery_broker, "backend": backend or settings.celery_backend,
            "include": [], "config_source": celery_app_config(settings)}
