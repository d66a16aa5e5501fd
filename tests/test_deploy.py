"""The compose deployment, as far as a machine without a container engine can check it: every service's
command, ports and environment against the project's code and settings, the Dockerfile against the
paths the services use, and ``deploy/dagster.yaml`` through Dagster's own config validation and by
opening a real Dagster instance from it on a throw-away PostgreSQL server."""
from __future__ import annotations

import ast
import importlib
import re
import shutil
import subprocess
import sys
import uuid
from pathlib import Path
from urllib.parse import urlparse

import pytest
import yaml

from . import compose
from .pg import fresh_database, local_server

pytestmark = pytest.mark.dagster

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = compose.load()  # as written (secrets are ${VAR:?...} references to .env)
SERVICES = COMPOSE["services"]
ENV = compose.deploy_env()  # a .env as `bore deploy init` writes it
RESOLVED = compose.load(env=ENV)["services"]  # what the containers get
DOCKERFILE = (ROOT / "Dockerfile").read_text()
WORKSPACE = yaml.safe_load((ROOT / "deploy" / "workspace.yaml").read_text())


def env_of(name: str) -> dict:
    """The environment service ``name`` gets, with the secrets of :data:`ENV`."""
    return {k: str(v) for k, v in (RESOLVED[name].get("environment") or {}).items()}


def arg(cmd: list[str], flag: str) -> str:
    assert flag in cmd, f"{flag} missing from {cmd}"
    return cmd[cmd.index(flag) + 1]


SETTINGS = ROOT / "pipelines" / "settings.py"  # every BORE_* variable is read there, once


def env_vars_read_by_code() -> set[str]:
    """The BORE_* names ``pipelines/settings.py`` names as string literals (comments and docstrings
    do not count: a variable only mentioned there is not read)."""
    tree = ast.parse(SETTINGS.read_text())
    return {n.value for n in ast.walk(tree)
            if isinstance(n, ast.Constant) and isinstance(n.value, str) and re.fullmatch(r"BORE_[A-Z0-9_]+", n.value)}


@pytest.fixture(scope="module")
def pg_server():
    with local_server() as (url, why):
        yield url, why


# the services running the project's image; the writers hold the store's, the catalog's and the broker's credentials
BORE_SERVICES = ("pools", "catalog", "code", "webserver", "daemon", "worker", "planner")
WRITERS = ("catalog", "code", "worker")


def test_services_and_images():
    assert set(SERVICES) == {"postgres", "minio", "minio-init", "redis", "pools", "catalog", "code", "webserver",
                             "daemon", "worker", "proxy", "planner"}
    assert SERVICES["code"]["build"] == "."
    # webserver, daemon, workers and the one-shot services run the image the code service builds, tagged
    # with the project's version
    import tomllib

    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert {SERVICES[n]["image"] for n in BORE_SERVICES} == {SERVICES["code"]["image"]} == {f"bore-health:{version}"}
    for name in BORE_SERVICES:
        for dep in SERVICES[name]["depends_on"]:
            assert dep in SERVICES


def test_compose_file_follows_the_compose_specification(tmp_path):
    """check-jsonschema's copy of the Compose specification's schema (no container engine needed);
    a file breaking it is refused, so the check can fail."""
    exe = Path(sys.executable).parent / "check-jsonschema"
    if not exe.exists():
        pytest.skip("check-jsonschema is not installed (pip install '.[test]')")
    check = lambda path: subprocess.run([str(exe), "--builtin-schema", "vendor.compose-spec", str(path)],  # noqa: E731
                                        capture_output=True, text=True, timeout=120)
    r = check(ROOT / "docker-compose.yml")
    assert r.returncode == 0, r.stdout + r.stderr
    bad = tmp_path / "docker-compose.yml"
    bad.write_text(yaml.safe_dump({**COMPOSE, "services": {**SERVICES, "worker": {**SERVICES["worker"],
                                                                                   "depends_on": 7}}}))
    assert check(bad).returncode != 0


def test_workers_scale_and_share_the_broker_and_storage():
    """`docker compose up --scale worker=N`: no fixed name or host port; every service of the image
    reaches the same broker; the daemon's run launcher holds the broker's password and nothing else of
    theirs."""
    from pipelines.dagster.celery_local import WORKER_COMMAND

    worker = SERVICES["worker"]
    assert "container_name" not in worker and "ports" not in worker
    assert worker["command"] == WORKER_COMMAND
    assert arg(SERVICES["code"]["command"], "-m") == "pipelines.dagster.celery_definitions"
    redis_port = [int(p) for p in SERVICES["redis"]["expose"]]
    for name in WRITERS:
        env = env_of(name)
        for var in ("BORE_CELERY_BROKER", "BORE_CELERY_BACKEND"):
            u = urlparse(env[var])
            assert u.scheme == "redis" and u.hostname == "redis" and u.port in redis_port, (name, var)
            # the broker's password: the one redis requires
            assert u.password == env_of("redis")["REDIS_PASSWORD"] == ENV["BORE_REDIS_PASSWORD"]
        assert env["BORE_STORE"].startswith("s3://")
    assert env_of("worker") == env_of("code")  # workers rebuild the same definitions as the code location
    # the daemon sends the runs to the workers (deploy/dagster.yaml: CeleryRunLauncher): the same broker
    daemon = env_of("daemon")
    assert {v: daemon[v] for v in ("BORE_CELERY_BROKER", "BORE_CELERY_BACKEND")} == \
        {v: env_of("worker")[v] for v in ("BORE_CELERY_BROKER", "BORE_CELERY_BACKEND")}
    assert not {k for k in daemon if k.startswith("BORE_")} - {"BORE_CELERY_BROKER", "BORE_CELERY_BACKEND"}
    assert "redis" in SERVICES["daemon"]["depends_on"]
    for name in set(BORE_SERVICES) - set(WRITERS) - {"daemon"}:  # the others hold no broker, store or writer key
        assert not {"BORE_CELERY_BROKER", "BORE_CELERY_BACKEND"} & set(env_of(name)), name
    for name in set(BORE_SERVICES) - set(WRITERS):
        assert ENV["BORE_S3_WRITER_SECRET"] not in str(env_of(name)), name
    assert "redis" in worker["depends_on"] and "redis" in SERVICES["code"]["depends_on"]
    # the store writer's pool is set once, before the code location and the workers start
    from pipelines.dagster.run_assets import stored_run

    assert SERVICES["pools"]["command"] == ["dagster", "instance", "concurrency", "set", stored_run.op.pool, "1"]
    for name in ("code", "worker"):
        assert SERVICES[name]["depends_on"]["pools"] == {"condition": "service_completed_successfully"}


def test_code_location_command_loads_the_project():
    cmd = SERVICES["code"]["command"]
    assert cmd[:3] == ["dagster", "code-server", "start"]
    module = arg(cmd, "-m")
    defs = importlib.import_module(module).defs  # the module really exists and loads
    import dagster as dg

    assert isinstance(defs, dg.Definitions)
    assert defs.resolve_job_def("ingest_run_job") is not None
    # the workspace points the webserver and the daemon at this service and port
    [entry] = WORKSPACE["load_from"]
    grpc = entry["grpc_server"]
    assert grpc["host"] == "code" and int(grpc["port"]) == int(arg(cmd, "-p"))
    assert str(grpc["port"]) in [str(p) for p in SERVICES["code"]["expose"]]
    assert f"-m\", \"{module}\"" in DOCKERFILE.replace("'", '"')  # the image's default command agrees


def test_webserver_and_daemon_commands():
    web, daemon = SERVICES["webserver"]["command"], SERVICES["daemon"]["command"]
    assert web[0] == "dagster-webserver" and daemon[:2] == ["dagster-daemon", "run"]
    assert "ports" not in SERVICES["webserver"]  # the UI only through the proxy, which reaches it on -p
    assert f"set $dagster http://webserver:{arg(web, '-p')};" in (ROOT / "deploy" / "nginx" / "bore.conf").read_text()
    assert arg(web, "-p") in [str(p) for p in SERVICES["webserver"]["expose"]]
    assert set(SERVICES["proxy"]["networks"]) & set(SERVICES["webserver"]["networks"]) == {"edge"}
    ws = arg(web, "-w")
    assert arg(daemon, "-w") == ws
    assert f"COPY deploy/workspace.yaml {ws}" in DOCKERFILE
    for exe in ("dagster-webserver", "dagster-daemon", "dagster"):  # the entry points the image installs
        assert (Path(sys.executable).parent / exe).exists(), exe


def test_environment_matches_the_code():
    from pipelines.settings import Settings

    read = env_vars_read_by_code()
    assert {"BORE_STORE", "BORE_CATALOG_URL", "BORE_INBOX", "BORE_S3_ENDPOINT", "BORE_READ_ONLY"} <= read
    init_sql = (ROOT / "deploy" / "postgres-init.sh").read_text()
    [init] = [v for v in SERVICES["postgres"]["volumes"] if "docker-entrypoint-initdb.d" in v]
    assert init.split(":")[0] == "./deploy/postgres-init.sh"
    minio_cmd = SERVICES["minio"]["command"]
    minio_init = (ROOT / "deploy" / "minio" / "minio-init.sh").read_text()
    for name in BORE_SERVICES:
        env = env_of(name)
        assert {k for k in env if k.startswith("BORE_")} <= read, "a BORE_ variable the code never reads"
        for k, v in env.items():  # and each really changes the settings the code runs with
            if k.startswith("BORE_"):
                assert Settings.from_env({k: v}) != Settings.from_env({}), f"{k}={v} is not read by Settings"
        if "BORE_CATALOG_URL" in env:
            assert env["BORE_STORE"].startswith("s3://")
            # the catalog: the compose PostgreSQL and the database the init script creates, as the writer
            # role (the writers) or the reader role the migrations create (the planner)
            cat = urlparse(env["BORE_CATALOG_URL"])
            assert cat.scheme == "postgresql+psycopg" and cat.hostname == "postgres" and cat.port == 5432
            assert str(cat.port) in SERVICES["postgres"]["expose"]
            db = cat.path.lstrip("/")
            assert f"CREATE DATABASE {db} OWNER bore;" in init_sql
            if name == "planner":
                from storage.catalog_db import READER_ROLE

                assert env["BORE_READ_ONLY"] == "1" and cat.username == READER_ROLE
                assert cat.password == ENV["BORE_PG_READER_PASSWORD"]
                assert env["AWS_ACCESS_KEY_ID"] == ENV["BORE_S3_READER_KEY_ID"]
                assert env["AWS_SECRET_ACCESS_KEY"] == ENV["BORE_S3_READER_SECRET"]
            else:
                assert "BORE_READ_ONLY" not in env and cat.username == "bore" and "CREATE ROLE bore LOGIN" in init_sql
                assert cat.password == env["DAGSTER_PG_PASSWORD"] == env_of("postgres")["BORE_PG_PASSWORD"]
                assert env["AWS_ACCESS_KEY_ID"] == ENV["BORE_S3_WRITER_KEY_ID"]
                assert env["AWS_SECRET_ACCESS_KEY"] == ENV["BORE_S3_WRITER_SECRET"]
            # the store's object storage: MinIO's API port, with a user minio-init creates
            s3 = urlparse(env["BORE_S3_ENDPOINT"])
            assert s3.hostname == "minio" and f":{s3.port}" == arg(minio_cmd, "--address")
            key_var = SERVICES[name]["environment"]["AWS_ACCESS_KEY_ID"][2:].split(":")[0]
            secret_var = key_var.replace("_KEY_ID", "_SECRET")
            for var, value in ((key_var, env["AWS_ACCESS_KEY_ID"]), (secret_var, env["AWS_SECRET_ACCESS_KEY"])):
                assert env_of("minio-init")[var] == value and f'"${var}"' in minio_init
        if name == "planner":
            continue
        # Dagster's storage: the variables dagster.yaml reads, pointing at the same server
        assert env["DAGSTER_HOME"] == "/opt/dagster/home" and "COPY deploy/dagster.yaml /opt/dagster/home/dagster.yaml" \
            in DOCKERFILE
        assert (env["DAGSTER_PG_USER"], env["DAGSTER_PG_DB"]) == ("bore", "dagster")
        assert env["DAGSTER_PG_PASSWORD"] == env_of("postgres")["BORE_PG_PASSWORD"]
        assert "CREATE DATABASE dagster OWNER bore;" in init_sql
        assert env["DAGSTER_PG_HOST"] == "postgres" and env["DAGSTER_PG_PORT"] == "5432"
    # the variables dagster.yaml reads are all set
    wanted = set(re.findall(r"env:\s*([A-Z_]+)", (ROOT / "deploy" / "dagster.yaml").read_text()))
    assert wanted and wanted <= set(env_of("daemon"))


def test_dockerfile_copies_what_the_package_needs():
    for pkg in ("analytics", "sensors", "storage", "pipelines"):
        assert f"COPY {pkg} {pkg}" in DOCKERFILE
    assert '".[deploy,distributed]"' in DOCKERFILE
    import tomllib

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert any(d.startswith("dagster-postgres") for d in extras["deploy"])
    assert any(d.startswith("dagster-celery") for d in extras["distributed"])


def test_dagster_yaml_passes_dagsters_validation(tmp_path, monkeypatch):
    from dagster._core.instance.config import dagster_instance_config

    shutil.copy(ROOT / "deploy" / "dagster.yaml", tmp_path / "dagster.yaml")
    for k, v in env_of("daemon").items():
        monkeypatch.setenv(k, v)
    config, custom_class = dagster_instance_config(str(tmp_path))
    assert custom_class is None
    assert config["run_coordinator"]["class"] == "QueuedRunCoordinator"
    assert config["run_retries"]["enabled"] is True and config["run_retries"]["max_retries"] == 2
    assert "postgres" in config["storage"]
    # a broken file is refused by the same validation (the test can fail)
    (tmp_path / "dagster.yaml").write_text("run_retries:\n  enabled: maybe\n")
    with pytest.raises(Exception, match="run_retries|enabled"):
        dagster_instance_config(str(tmp_path))


def test_make_dagster_is_what_the_live_bench_measures(tmp_path):
    """``make dagster`` and ``bore bench live`` start the same command (``MAKE_DAGSTER_ARGS``), and its
    dagster.yaml is valid to Dagster: the warm run launcher, whose queue folder is the run queue,
    behind Dagster's DefaultRunCoordinator (no dequeue poll)."""
    import shlex

    from dagster._core.instance.config import dagster_instance_config

    from pipelines.bench.live import MAKE_DAGSTER_ARGS

    recipe = re.search(r"^dagster:.*\n((?:\t.*\n)+)", (ROOT / "Makefile").read_text(), flags=re.M).group(1)
    line = next(ln for ln in recipe.splitlines() if "$(BIN)/python -m pipelines.dagster.local" in ln)
    assert tuple(shlex.split(line.split("$(BIN)/python", 1)[1])[:len(MAKE_DAGSTER_ARGS)]) == MAKE_DAGSTER_ARGS
    shutil.copy(ROOT / "pipelines" / "dagster" / "dagster-dev.yaml", tmp_path / "dagster.yaml")
    config, _ = dagster_instance_config(str(tmp_path))
    assert config["run_coordinator"]["class"] == "DefaultRunCoordinator"
    assert config["run_launcher"]["module"] == "pipelines.dagster.warm"


def test_each_sensor_ticks_on_a_wake_up_of_the_sensor_daemon():
    """The sensor daemon wakes every 5 s and ticks a sensor whose minimum interval has passed since
    its last tick began: a minimum of exactly 10 s ticked every 10-15 s. Each sensor's minimum is a
    second under a multiple of that loop, so it ticks when it says (a Dagster whose loop changed
    fails here, not as slower runs)."""
    from dagster._daemon.sensor import MIN_INTERVAL_LOOP_TIME

    from pipelines.dagster import sensors

    assert MIN_INTERVAL_LOOP_TIME == 5
    ticks = {"inbox_sensor": sensors.INBOX_TICK_S, "fleet_sensor": sensors.FLEET_TICK_S,
             "config_change_sensor": sensors.CONFIG_TICK_S}
    assert {s.name for s in sensors.SENSORS} == set(ticks)
    for s in sensors.SENSORS:
        assert ticks[s.name] % MIN_INTERVAL_LOOP_TIME == 0
        assert ticks[s.name] - MIN_INTERVAL_LOOP_TIME < s.minimum_interval_seconds < ticks[s.name], s.name
    assert sensors.INBOX_TICK_S == 10


def test_two_launches_at_once_start_one_warm_worker(tmp_path, monkeypatch):
    """The daemon and the webserver both launch runs (DefaultRunCoordinator): two ``ensure_workers`` at
    once, each finding no worker, must start one worker between them, not two (the lock)."""
    import threading
    import time

    from pipelines.dagster import warm

    started, asked = [], []
    real_popen = subprocess.Popen

    def slow_popen(cmd, *a, **kw):  # a stand-in worker (its command line names the module, as _alive checks)
        if "pipelines.dagster.warm" not in cmd:  # another thread of this process (an earlier test's): its own
            return real_popen(cmd, *a, **kw)
        asked.append(cmd)
        time.sleep(0.3)  # the window in which a second launch, unlocked, would start another
        p = real_popen([sys.executable, "-c", "import time; time.sleep(30)", "pipelines.dagster.warm"],
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        started.append(p)
        return p

    monkeypatch.setattr(warm.subprocess, "Popen", slow_popen)
    launchers = [warm.WarmRunLauncher(workers=1, queue_dir=str(tmp_path / "warm")) for _ in range(2)]
    home = type("Instance", (), {"root_directory": str(tmp_path)})()  # what ensure_workers reads of it
    monkeypatch.setattr(warm.WarmRunLauncher, "_instance", property(lambda self: home))
    got, gate = [], threading.Barrier(2)

    def launch(la):
        gate.wait()
        got.append(tuple(la.ensure_workers()))

    threads = [threading.Thread(target=launch, args=(la,)) for la in launchers]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(20)
        assert len(started) == 1, f"{len(started)} workers started: {asked}"
        assert got[0] == got[1] == (started[0].pid,)
    finally:
        for p in started:
            p.kill()
            p.wait()


@pytest.mark.postgres
def test_dagster_instance_opens_from_dagster_yaml_on_postgres(tmp_path, monkeypatch, pg_server):
    """The deployment's instance, built by Dagster from deploy/dagster.yaml, on a real PostgreSQL."""
    url, why = pg_server
    if url is None:
        pytest.skip(f"PostgreSQL not reachable: {why}")
    import dagster as dg
    from dagster import DagsterInstance
    from dagster._core.run_coordinator import QueuedRunCoordinator

    u = urlparse(fresh_database(url, f"dagster_{uuid.uuid4().hex[:8]}").replace("+psycopg", ""))
    shutil.copy(ROOT / "deploy" / "dagster.yaml", tmp_path / "dagster.yaml")
    monkeypatch.setenv("DAGSTER_HOME", str(tmp_path))
    monkeypatch.setenv("DAGSTER_PG_USER", u.username)
    monkeypatch.setenv("DAGSTER_PG_PASSWORD", u.password or "")
    monkeypatch.setenv("DAGSTER_PG_HOST", u.hostname)
    monkeypatch.setenv("DAGSTER_PG_PORT", str(u.port))
    monkeypatch.setenv("DAGSTER_PG_DB", u.path.lstrip("/"))
    instance = DagsterInstance.get()
    try:
        assert type(instance.run_storage).__name__ == "PostgresRunStorage"
        assert type(instance.event_log_storage).__name__ == "PostgresEventLogStorage"
        assert isinstance(instance.run_coordinator, QueuedRunCoordinator)
        assert instance.run_retries_enabled and instance.run_retries_max_retries == 2
        assert instance.get_runs_count() == 0  # the schema was created and answers

        @dg.asset
        def probe():
            return 1

        assert dg.materialize([probe], instance=instance).success  # runs, events (NOTIFY) and reads back
        assert instance.get_runs_count() == 1
        assert instance.fetch_materializations(dg.AssetKey("probe"), limit=1).records
    finally:
        instance.dispose()
