"""The Celery app the workers run: ``dagster-celery worker start -A pipelines.dagster.celery_app``
(or ``celery -A pipelines.dagster.celery_app worker``).

dagster_celery's own ``dagster_celery.app`` reads its broker from a generated config module; this one
takes the broker, the backend and the delivery settings from ``pipelines.settings``
(``BORE_CELERY_BROKER``, ``BORE_CELERY_BACKEND``, ``BORE_CELERY_VISIBILITY_TIMEOUT_S``) exactly as the
executor does (``pipelines.dagster.celery_jobs.executor_config``), so the two cannot disagree. The
code location is imported here, before Celery forks its pool processes, so that a step does not
pay the imports (dagster, numba, the project) when it starts."""
from __future__ import annotations

from dagster_celery.executor import CeleryExecutor
from dagster_celery.make_app import make_app
from dagster_celery.tasks import create_task

from pipelines.settings import get_settings

from . import celery_definitions  # noqa: F401  (imported before the pool forks)
from .celery_jobs import executor_config

app = make_app(CeleryExecutor.for_cli(**executor_config(get_settings())).app_args())
execute_plan = create_task(app)
