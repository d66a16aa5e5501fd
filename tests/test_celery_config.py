"""The distributed executor's configuration, without a broker: the executor and the workers' app take
the same broker, backend and delivery settings from pipelines.settings, the jobs keep their names,
and the intermediate results go where the setting says (a folder, or S3 on a loopback moto server)."""
from __future__ import annotations

import pytest

pytest.importorskip("dagster_celery", reason="the distributed extra is not installed (pip install '.[distributed]')")

import dagster as dg  # noqa: E402

from pipelines.dagster import celery_jobs  # noqa: E402
from pipelines.settings import Settings  # noqa: E402
from tests.helpers import moto_server  # noqa: E402

pytestmark = pytest.mark.dagster

S = Settings(celery_broker="redis://broker-host:6379/0", celery_backend="redis://broker-host:6379/1",
             celery_visibility_timeout_s=42.0)


def test_executor_config_comes_from_the_settings_and_validates():
    cfg = celery_jobs.executor_config(S)
    assert set(cfg) == {"broker", "backend", "include", "config_source"}
    assert (cfg["broker"], cfg["backend"]) == (S.celery_broker, S.celery_backend)
    src = cfg["config_source"]
    assert src["task_acks_late"] and src["task_reject_on_worker_lost"] and src["worker_prefetch_multiplier"] == 1
    assert src["broker_transport_options"]["visibility_timeout"] == 42.0
    # dagster_celery's own validation of the executor config accepts it
    from dagster._config import validate_config
    from dagster_celery import celery_executor

    assert validate_config(celery_executor.config_schema.config_type, cfg).success
    assert not validate_config(celery_executor.config_schema.config_type, {**cfg, "brokr": "x"}).success


@pytest.mark.filterwarnings("ignore:Task name 'execute_plan' is already registered")
def test_the_workers_app_and_the_executor_agree(monkeypatch):
    """The worker module builds its app from the same settings (here through the environment)."""
    import importlib

    monkeypatch.setenv("BORE_CELERY_BROKER", S.celery_broker)
    monkeypatch.setenv("BORE_CELERY_BACKEND", S.celery_backend)
    monkeypatch.setenv("BORE_CELERY_VISIBILITY_TIMEOUT_S", "42")
    from pipelines.dagster import celery_app

    app = importlib.reload(celery_app).app
    assert app.conf.broker_url == S.celery_broker and app.conf.result_backend == S.celery_backend
    assert app.conf.task_acks_late is True and app.conf.task_reject_on_worker_lost is True
    assert app.conf.broker_transport_options["visibility_timeout"] == 42.0
    assert "execute_plan" in app.tasks  # the task the executor submits (dagster_celery.tasks)
    # ours, which keeps one instance per worker process (pipelines/dagster/celery_app.py), not upstream's
    assert app.tasks["execute_plan"].run.__module__ == "pipelines.dagster.celery_app"


def test_a_worker_process_builds_one_instance_per_ref_with_pooled_connections(tmp_path, monkeypatch):
    """Steps of a worker reuse the instance of their ref, pooled once (the upstream task built one per
    step, each PostgreSQL query on a new connection); another ref gets its own."""
    from pipelines.dagster import celery_app

    pooled = []
    monkeypatch.setattr(dg.DagsterInstance, "optimize_for_webserver",
                        lambda self, *args: pooled.append((self, args)))
    monkeypatch.setattr(celery_app, "_instances", {})
    for h in ("a", "b"):
        (tmp_path / h).mkdir()
    refs = [dg.DagsterInstance.local_temp(str(tmp_path / h)).get_ref() for h in ("a", "b")]
    try:
        a = celery_app._instance(refs[0])
        assert celery_app._instance(refs[0]) is a
        b = celery_app._instance(refs[1])
        assert b is not a and celery_app._instance(refs[1]) is b
        pool = celery_app.POOL
        assert pooled == [(a, (pool["statement_timeout"], pool["pool_recycle"], pool["max_overflow"])),
                          (b, (pool["statement_timeout"], pool["pool_recycle"], pool["max_overflow"]))]
    finally:
        for inst in celery_app._instances.values():
            inst.dispose()


def test_the_orchestrator_looks_for_step_results_ten_times_a_second():
    """dagster_celery's execution loop sleeps its module's TICK_SECONDS between looks (1 s of its own);
    importing the code location's jobs sets it to RESULT_POLL_S. A dagster_celery without that
    constant, or whose loop no longer sleeps on it, fails here rather than as slower runs."""
    import inspect

    from dagster_celery import core_execution_loop

    assert celery_jobs.RESULT_POLL_S == 0.1
    assert core_execution_loop.TICK_SECONDS == celery_jobs.RESULT_POLL_S
    assert "time.sleep(TICK_SECONDS)" in inspect.getsource(core_execution_loop.core_celery_execution_loop)


def test_jobs_keep_their_names_and_run_on_celery():
    from pipelines.dagster.celery_definitions import build_celery_definitions

    defs = build_celery_definitions(settings=S)
    for name in ("ingest_run_job", "reprocess_launcher_job", "fleet_job"):
        assert defs.resolve_job_def(name).executor_def.name == celery_jobs.EXECUTOR_NAME
    targets = {s.name: s.job_name for s in defs.sensors}
    assert targets == {"inbox_sensor": "ingest_run_job", "fleet_sensor": "fleet_job",
                       "config_change_sensor": "reprocess_launcher_job"}
    from pipelines.dagster.run_assets import stored_run

    assert stored_run.op.pool == "bore_store"  # the store writer's pool, limited to 1 by the instance


def test_intermediate_results_location(tmp_path):
    assert celery_jobs.shared_io_manager(Settings()) is None  # Dagster's default: the instance's folder
    fs = celery_jobs.shared_io_manager(Settings(dagster_io=str(tmp_path)))
    assert isinstance(fs, dg.FilesystemIOManager) and fs.base_dir == str(tmp_path)
    s3 = celery_jobs.shared_io_manager(Settings(dagster_io="s3://b/io", s3_endpoint="http://minio:9000"))
    assert isinstance(s3, celery_jobs.ObjectPickleIOManager) and s3.s3_endpoint == "http://minio:9000"


@pytest.fixture()
def s3(monkeypatch):
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "bore-test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "bore-test-secret")
    with moto_server() as url:
        yield url


@pytest.mark.s3
def test_pickles_go_through_s3(s3):
    import numpy as np

    from storage.objectstore import s3_filesystem

    parts = dg.StaticPartitionsDefinition(["L01-000300-a", "odd/id %"])

    @dg.asset(partitions_def=parts)
    def upstream(context) -> dict:
        return {"key": context.partition_key, "values": np.arange(5.0)}

    @dg.asset(partitions_def=parts)
    def downstream(upstream: dict) -> float:
        return float(upstream["values"].sum())

    io = celery_jobs.ObjectPickleIOManager(location="s3://bore-io/dagster", s3_endpoint=s3)
    for key in parts.get_partition_keys():
        res = dg.materialize([upstream, downstream], partition_key=key, resources={"io_manager": io})
        assert res.success and res.output_for_node("downstream") == 10.0
    fs = s3_filesystem(s3)
    keys = sorted(i.path for i in fs.get_file_info(dg_selector("bore-io/dagster")) if i.is_file)
    assert keys == ["bore-io/dagster/downstream/L01-000300-a.pickle", "bore-io/dagster/downstream/odd%2Fid%20%25.pickle",
                    "bore-io/dagster/upstream/L01-000300-a.pickle", "bore-io/dagster/upstream/odd%2Fid%20%25.pickle"]


def dg_selector(base: str):  # a recursive listing of a prefix
    import pyarrow.fs as pafs

    return pafs.FileSelector(base, recursive=True)
