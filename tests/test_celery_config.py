"""The Celery deployment's configuration, without a broker: the run launcher and the workers' app take
the same broker, backend and delivery settings from pipelines.settings; the code location's jobs keep
their names and run their steps in one process; the worker's run task drops a canceled run, ignores
an ended one and frees the store-writer slot of a run whose worker died."""
from __future__ import annotations

import time

import pytest

pytest.importorskip("dagster_celery", reason="the distributed extra is not installed (pip install '.[distributed]')")

import dagster as dg  # noqa: E402

from pipelines.dagster import celery_jobs  # noqa: E402
from pipelines.settings import Settings  # noqa: E402

pytestmark = pytest.mark.dagster

S = Settings(celery_broker="redis://broker-host:6379/0", celery_backend="redis://broker-host:6379/1",
             celery_visibility_timeout_s=42.0)


def test_app_config_comes_from_the_settings():
    args = celery_jobs.app_args(S)
    assert set(args) == {"broker", "backend", "include", "config_source"}
    assert (args["broker"], args["backend"]) == (S.celery_broker, S.celery_backend)
    src = args["config_source"]
    assert src["task_acks_late"] and src["task_reject_on_worker_lost"] and src["worker_prefetch_multiplier"] == 1
    assert src["broker_transport_options"]["visibility_timeout"] == 42.0
    assert celery_jobs.app_args(S, broker="redis://other:1/0")["broker"] == "redis://other:1/0"


def _env(monkeypatch):
    monkeypatch.setenv("BORE_CELERY_BROKER", S.celery_broker)
    monkeypatch.setenv("BORE_CELERY_BACKEND", S.celery_backend)
    monkeypatch.setenv("BORE_CELERY_VISIBILITY_TIMEOUT_S", "42")


@pytest.mark.filterwarnings("ignore:Task name '(execute|resume)_job' is already registered")
def test_the_workers_app_and_the_launcher_agree(monkeypatch):
    """The worker module and the run launcher build their apps from the same settings (here through
    the environment); the launcher's config in dagster.yaml may name another broker."""
    import importlib

    from dagster._config import validate_config
    from dagster_celery.config import TASK_EXECUTE_JOB_NAME, TASK_RESUME_JOB_NAME

    from pipelines.dagster.celery_runs import CeleryRunLauncher

    _env(monkeypatch)
    from pipelines.dagster import celery_app

    app = importlib.reload(celery_app).app
    launcher = CeleryRunLauncher()
    for conf in (app.conf, launcher.celery.conf):
        assert conf.broker_url == S.celery_broker and conf.result_backend == S.celery_backend
        assert conf.task_acks_late is True and conf.task_reject_on_worker_lost is True
        assert conf.broker_transport_options["visibility_timeout"] == 42.0
    # the tasks dagster_celery's launcher sends, ours (one instance per process, resume, cancel)
    for name in (TASK_EXECUTE_JOB_NAME, TASK_RESUME_JOB_NAME):
        assert app.tasks[name].run.__module__ == "pipelines.dagster.celery_app"
    other = CeleryRunLauncher(broker="redis://elsewhere:6379/0")
    assert other.celery.conf.broker_url == "redis://elsewhere:6379/0"
    schema = CeleryRunLauncher.config_type()
    from dagster._config import process_config
    from dagster._config.field_utils import convert_potential_field

    field = convert_potential_field(schema)
    assert validate_config(field.config_type, {"broker": "redis://x:1/0"}).success
    assert not validate_config(field.config_type, {"brokr": "x"}).success
    assert process_config(field.config_type, {}).value == {"broker": None, "backend": None}


def test_a_worker_process_builds_one_instance_per_ref_with_pooled_connections(tmp_path, monkeypatch):
    """Runs of a worker reuse the instance of their ref, pooled once (the upstream task built one per
    run, each PostgreSQL query on a new connection); another ref gets its own."""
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


def test_jobs_keep_their_names_and_run_their_steps_in_one_process():
    from pipelines.dagster.celery_definitions import defs
    from pipelines.dagster.io import IN_PROCESS
    from pipelines.dagster.run_assets import stored_run

    for name in ("ingest_run_job", "reprocess_launcher_job", "fleet_job"):
        job = defs.resolve_job_def(name)
        assert job.executor_def.name == IN_PROCESS
        assert job.tags.get("dagster/retry_strategy") == "ALL_STEPS"  # a retry cannot start mid-run
    targets = {s.name: s.job_name for s in defs.sensors}
    assert targets == {"inbox_sensor": "ingest_run_job", "fleet_sensor": "fleet_job",
                       "config_change_sensor": "reprocess_launcher_job"}
    assert stored_run.op.pool == "bore_store"  # the store writer's pool, limited to 1 by the instance


@dg.op
def _noop():
    return 1


@dg.job
def _tiny():
    _noop()


class _Task:
    """What the worker's task reads of Celery's ``self``."""

    class request:  # noqa: N801
        hostname, id = "w9@host", "task-1"


@pytest.fixture()
def instance(tmp_path):
    with dg.instance_for_test(temp_dir=str(tmp_path)) as inst:
        yield inst


def _packed(instance, run):
    from dagster._grpc.types import ExecuteRunArgs
    from dagster._serdes import pack_value

    origin = dg.reconstructable(_tiny).get_python_origin()
    return pack_value(ExecuteRunArgs(job_origin=origin, run_id=run.run_id, instance_ref=instance.get_ref()))


def test_a_run_canceled_in_the_queue_is_dropped_and_an_ended_one_ignored(instance, monkeypatch):
    from pipelines.dagster import celery_app
    from pipelines.dagster.celery_runs import CeleryRunLauncher

    monkeypatch.setattr(celery_app, "_instances", {})
    run = instance.create_run_for_job(_tiny, status=dg.DagsterRunStatus.STARTING)
    launcher = CeleryRunLauncher()
    launcher.register_instance(instance)
    assert launcher.terminate(run.run_id)  # no broker needed: the run is marked CANCELING
    assert instance.get_run_by_id(run.run_id).status == dg.DagsterRunStatus.CANCELING
    assert celery_app.execute_run(_Task, _packed(instance, run)) == 0
    assert instance.get_run_by_id(run.run_id).status == dg.DagsterRunStatus.CANCELED
    assert not launcher.terminate(run.run_id)  # ended: nothing to terminate
    n_events = len(instance.all_logs(run.run_id))
    assert celery_app.execute_run(_Task, _packed(instance, run)) == 0  # a late redelivery: nothing run
    logs = instance.all_logs(run.run_id)
    assert len(logs) == n_events + 1 and "nothing to do" in logs[-1].message
    for inst in celery_app._instances.values():
        inst.dispose()


def test_a_dead_worker_s_store_slot_is_freed_and_a_live_one_s_kept(instance):
    from pipelines.dagster.celery_app import HEARTBEAT_TTL_S, beat, free_dead_holders

    storage = instance.event_log_storage
    if not storage.supports_global_concurrency_limits:
        pytest.skip("this instance's storage has no pools")
    storage.set_concurrency_slots("bore_store", 4)
    now = time.time()
    beats = {"dead": now - HEARTBEAT_TTL_S - 1, "alive": now - 1, "silent": None}
    runs = {}
    for name, t in beats.items():
        runs[name] = instance.create_run_for_job(_tiny, status=dg.DagsterRunStatus.STARTED)
        if t is not None:
            beat(instance, runs[name].run_id, t)
    runs["ended"] = instance.create_run_for_job(_tiny, status=dg.DagsterRunStatus.SUCCESS)
    beat(instance, runs["ended"].run_id, now)
    runs["me"] = instance.create_run_for_job(_tiny, status=dg.DagsterRunStatus.STARTED)
    beat(instance, runs["me"].run_id, now - 3600)
    for name in ("dead", "alive", "silent", "ended"):
        assert storage.claim_concurrency_slot("bore_store", runs[name].run_id, "stored_run").is_claimed
    holders = lambda: {s.run_id for s in storage.get_concurrency_info("bore_store").claimed_slots}  # noqa: E731
    freed = free_dead_holders(instance, runs["me"].run_id, now)
    assert sorted(freed) == sorted([(runs["dead"].run_id, "stored_run"), (runs["ended"].run_id, "stored_run")])
    assert holders() == {runs["alive"].run_id, runs["silent"].run_id}
    assert any("No heartbeat from its Celery worker" in (e.message or "") for e in instance.all_logs(runs["dead"].run_id))
    assert free_dead_holders(instance, runs["me"].run_id, now) == []  # nothing more to free


def test_a_launch_through_an_unreachable_broker_fails_naming_the_setting(instance):
    """A daemon whose broker is wrong (or down) fails the launch with an error naming the setting and
    hiding the password, rather than kombu's bare connection error."""
    from dagster._core.errors import DagsterLaunchFailedError
    from dagster._core.launcher import LaunchRunContext

    from pipelines.dagster.celery_local import free_port
    from pipelines.dagster.celery_runs import CeleryRunLauncher

    port = free_port()  # nothing listens there
    launcher = CeleryRunLauncher(broker=f"redis://:s3cret@127.0.0.1:{port}/0",
                                 backend=f"redis://:s3cret@127.0.0.1:{port}/1")
    launcher.register_instance(instance)
    run = instance.create_run_for_job(_tiny, job_code_origin=dg.reconstructable(_tiny).get_python_origin())
    with pytest.raises(DagsterLaunchFailedError, match="BORE_CELERY_BROKER") as err:
        launcher.launch_run(LaunchRunContext(dagster_run=run, workspace=None))
    assert "s3cret" not in str(err.value) and f"127.0.0.1:{port}" in str(err.value)
