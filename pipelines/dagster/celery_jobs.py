"""The distributed executor (``pip install '.[distributed]'``): the asset jobs with every step a Celery
task on a worker (``dagster_celery.celery_executor``), and where their intermediate results go.

What makes it safe to lose a worker, and why each setting is here:

- ``task_acks_late``: a worker acknowledges a step's message only after the step returned, so a
  worker killed mid-step (``kill -9``, a lost machine) leaves the message unacknowledged in the
  broker. Redis gives an unacknowledged message to another worker once it has been out for the
  **visibility timeout** (``broker_transport_options.visibility_timeout``,
  ``BORE_CELERY_VISIBILITY_TIMEOUT_S``; every worker sweeps for such messages every 5 s, set here:
  kombu's default sweep is every 100 s). It must exceed the
  longest step, else a slow step is handed out twice (harmless, the steps are idempotent, but
  wasted). Without acks_late the message is acknowledged on receipt and the step is lost: the run
  waits for its result for ever (the Celery executor has no step timeout of its own).
- ``task_reject_on_worker_lost``: when only the worker's pool process dies (the OOM killer) and the
  worker itself lives on, the message is put back at once instead of failing the step.
- ``worker_prefetch_multiplier = 1``: a worker holds one message per pool process, so steps spread
  over the workers instead of queueing behind a busy one.
- Dagster's own ``RetryPolicy`` (every asset: 2 retries) covers exceptions raised in a step; it
  cannot see a worker that vanished, which is what the broker redelivery is for.

A redelivered step runs again from its inputs: the per-run steps write nothing but their output
(the IO manager overwrites it), and ``stored_run`` replaces the run atomically, so a step run twice
leaves one run. The store's one-writer rule across workers: the folder store's ``flock`` (every
process on one host) and the Dagster pool ``bore_store`` of ``stored_run`` (limit 1 in the
instance's ``concurrency.pools.default_limit``: the orchestrators claim the slot in the instance's
database before submitting the step, across hosts).

The intermediate results must be where every worker reaches them (``BORE_DAGSTER_IO``): a shared
folder (one host, or NFS), or ``s3://bucket/prefix`` (:class:`ObjectPickleIOManager`, pyarrow's S3
client as the store uses); unset, Dagster's default ``$DAGSTER_HOME/storage`` of the instance that
launched the run (fine on one host only).
"""
# no `from __future__ import annotations`: Dagster reads the resource annotations
import pickle
from typing import Optional

import dagster as dg
import pyarrow.fs as pafs
from dagster_celery import celery_executor
from dagster_celery import core_execution_loop as _celery_loop
from dagster_celery.defaults import broker_transport_options as _DAGSTER_TRANSPORT_OPTIONS

from pipelines.settings import Settings
from storage.ids import encode_id
from storage.objectstore import s3_filesystem

from .fleet_assets import FLEET
from .run_assets import PER_RUN

EXECUTOR_NAME = "bore_celery"
QUEUE = "dagster"  # dagster_celery's queue: what `dagster-celery worker start` listens on
#: How often a run's orchestrator asks the result backend whether its steps are done (s). dagster_celery
#: asks every second (``core_execution_loop.TICK_SECONDS``, a module constant read at each sleep), so
#: each of a run's six steps waited 0.5 s on average, up to 1 s, after it finished before the next was
#: sent: ~2.5 s of every run's DONE-to-queryable. Set here, on import: the orchestrating process
#: (``dagster api execute_run``) imports this code location before it executes a run. Each look is a
#: result-backend read per running step (redis: well under a millisecond).
RESULT_POLL_S = 0.1
_celery_loop.TICK_SECONDS = RESULT_POLL_S


def celery_app_config(settings: Settings) -> dict:
    """The Celery settings the orchestrators and the workers share (``config_source``)."""
    return {
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "broker_transport_options": {**_DAGSTER_TRANSPORT_OPTIONS,
                                     "visibility_timeout": float(settings.celery_visibility_timeout_s),
                                     # sweep for abandoned messages every 5 s (kombu's default: every
                                     # 10th 10-s tick, i.e. 100 s)
                                     "unacked_restore_interval": 5, "unacked_restore_throttle": 1,
                                     # a worker killed during a sweep holds its mutex this long
                                     "unacked_mutex_expire": 30},
        "result_expires": 7 * 24 * 3600,
        "broker_connection_retry_on_startup": True,
    }


def executor_config(settings: Settings) -> dict:
    """The ``celery_executor`` config (its keys: broker, backend, include, config_source)."""
    return {"broker": settings.celery_broker, "backend": settings.celery_backend,
            "include": [], "config_source": celery_app_config(settings)}


def bore_celery_executor(settings: Settings) -> dg.ExecutorDefinition:
    return celery_executor.configured(executor_config(settings), name=EXECUTOR_NAME)


class ObjectPickleIOManager(dg.ConfigurableIOManager):
    """Pickles of the steps' outputs under ``s3://bucket/prefix`` (assets: ``<asset>/<partition>``,
    other outputs: ``<run_id>/<step>/<output>``), written with pyarrow's S3 client."""

    location: str
    s3_endpoint: Optional[str] = None
    s3_region: str = "us-east-1"

    def _fs(self) -> pafs.FileSystem:
        return s3_filesystem(self.s3_endpoint, region=self.s3_region)

    def _key(self, context) -> str:
        parts = context.get_asset_identifier() if context.has_asset_key else context.get_identifier()
        base = self.location[len("s3://"):].rstrip("/")
        return "/".join([base] + [encode_id(p) if p else "_" for p in parts]) + ".pickle"

    def handle_output(self, context: dg.OutputContext, obj) -> None:
        key, fs = self._key(context), self._fs()
        fs.create_dir(key.rpartition("/")[0], recursive=True)
        with fs.open_output_stream(key) as f:
            f.write(pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))
        context.add_output_metadata({"uri": f"s3://{key}"})

    def load_input(self, context: dg.InputContext):
        with self._fs().open_input_stream(self._key(context)) as f:
            return pickle.loads(f.read())


def shared_io_manager(settings: Settings):
    """The IO manager every worker reaches (``BORE_DAGSTER_IO``); None: Dagster's default."""
    where = settings.dagster_io
    if not where:
        return None
    if where.startswith("s3://"):
        return ObjectPickleIOManager(location=where, s3_endpoint=settings.s3_endpoint, s3_region=settings.s3_region)
    return dg.FilesystemIOManager(base_dir=where)


def celery_jobs(settings: Settings) -> dict:
    """The jobs of ``pipelines.dagster.jobs`` under the same names, every step on a Celery worker (so
    the sensors, the fleet sensor's wait and the deployment's run tags work unchanged)."""
    ex = bore_celery_executor(settings)
    per_run = dg.AssetSelection.assets(*PER_RUN)
    return {
        "ingest_run_job": dg.define_asset_job(
            "ingest_run_job", selection=per_run, executor_def=ex,
            description="Ingest one inspection run (a partition of bore_runs), each step a Celery task."),
        "reprocess_launcher_job": dg.define_asset_job(
            "reprocess_launcher_job", selection=per_run, executor_def=ex,
            description="Re-process a run of a launcher's history, each step a Celery task."),
        "fleet_job": dg.define_asset_job(
            "fleet_job", selection=dg.AssetSelection.assets(*FLEET), executor_def=ex,
            description="Wear trends and maintenance alerts of the launchers in the run config, on a Celery worker."),
    }
