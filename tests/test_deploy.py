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

from .pg import fresh_database, local_server

pytestmark = pytest.mark.dagster

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
DOCKERFILE = (ROOT / "Dockerfile").read_text()
WORKSPACE = yaml.safe_load((ROOT / "deploy" / "workspace.yaml").read_text())


def env_of(name: str) -> dict:
    return {k: str(v) for k, v in (SERVICES[name].get("environment") or {}).items()}


def arg(cmd: list[str], flag: str) -> str:
    assert flag in cmd, f"{flag} missing from {cmd}"
    return cmd[cmd.index(flag) + 1]


def host_ports(name: str) -> dict[int, int]:
    """container port -> host port of a service's published ports."""
    out = {}
    for p in SERVICES[name].get("ports", []):
        host, container = str(p).split(":")[-2:]
        out[int(container)] = int(host)
    return out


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


BORE_SERVICES = ("pools", "code", "webserver", "daemon", "worker")  # the services running the project's image


def test_services_and_images():
    assert set(SERVICES) == {"postgres", "minio", "redis", "pools", "code", "webserver", "daemon", "worker"}
    assert SERVICES["code"]["build"] == "."
    # webserver, daemon and workers run the image the code service builds
    assert {SERVICES[n]["image"] for n in BORE_SERVICES} == {SERVICES["code"]["image"]}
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
    reaches the same broker and the same intermediate-results bucket."""
    from pipelines.dagster.celery_local import WORKER_COMMAND

    worker = SERVICES["worker"]
    assert "container_name" not in worker and "ports" not in worker
    assert worker["command"] == WORKER_COMMAND
    assert arg(SERVICES["code"]["command"], "-m") == "pipelines.dagster.celery_definitions"
    redis_port = [int(p) for p in SERVICES["redis"]["expose"]]
    for name in BORE_SERVICES:
        env = env_of(name)
        for var in ("BORE_CELERY_BROKER", "BORE_CELERY_BACKEND"):
            u = urlparse(env[var])
            assert u.scheme == "redis" and u.hostname == "redis" and u.port in redis_port, (name, var)
        assert env["BORE_DAGSTER_IO"].startswith("s3://") and env["BORE_STORE"].startswith("s3://")
    assert env_of("worker") == env_of("code")  # workers rebuild the same definitions as the code location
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
    assert host_ports("webserver") == {int(arg(web, "-p")): 3000}  # the UI at http://localhost:3000
    ws = arg(web, "-w")
    assert arg(daemon, "-w") == ws
    assert f"COPY deploy/workspace.yaml {ws}" in DOCKERFILE
    for exe in ("dagster-webserver", "dagster-daemon", "dagster"):  # the entry points the image installs
        assert (Path(sys.executable).parent / exe).exists(), exe


def test_environment_matches_the_code():
    from pipelines.settings import Settings

    read = env_vars_read_by_code()
    assert {"BORE_STORE", "BORE_CATALOG_URL", "BORE_INBOX", "BORE_S3_ENDPOINT"} <= read
    pg = env_of("postgres")
    minio = env_of("minio")
    minio_cmd = SERVICES["minio"]["command"]
    for name in BORE_SERVICES:
        env = env_of(name)
        assert {k for k in env if k.startswith("BORE_")} <= read, "a BORE_ variable the code never reads"
        for k, v in env.items():  # and each really changes the settings the code runs with
            if k.startswith("BORE_"):
                assert Settings.from_env({k: v}) != Settings.from_env({}), f"{k}={v} is not read by Settings"
        assert env["BORE_STORE"].startswith("s3://")
        # the catalog: the compose PostgreSQL, its user and password, the database the init script creates
        cat = urlparse(env["BORE_CATALOG_URL"])
        assert cat.scheme == "postgresql+psycopg" and cat.hostname == "postgres"
        assert (cat.username, cat.password) == (pg["POSTGRES_USER"], pg["POSTGRES_PASSWORD"])
        assert cat.port == 5432 and 5432 in host_ports("postgres")
        db = cat.path.lstrip("/")
        assert db != pg["POSTGRES_DB"]  # own database: both use an alembic_version table
        init = [v for v in SERVICES["postgres"]["volumes"] if "docker-entrypoint-initdb.d" in v]
        assert init and f"CREATE DATABASE {db}" in (ROOT / init[0].split(":")[0]).read_text()
        # Dagster's storage: the variables dagster.yaml reads, pointing at the same server
        assert env["DAGSTER_HOME"] == "/opt/dagster/home" and "COPY deploy/dagster.yaml /opt/dagster/home/dagster.yaml" \
            in DOCKERFILE
        assert (env["DAGSTER_PG_USER"], env["DAGSTER_PG_PASSWORD"], env["DAGSTER_PG_DB"]) == \
            (pg["POSTGRES_USER"], pg["POSTGRES_PASSWORD"], pg["POSTGRES_DB"])
        assert env["DAGSTER_PG_HOST"] == "postgres" and env["DAGSTER_PG_PORT"] == "5432"
        # the store's object storage: MinIO's API port and root credentials
        s3 = urlparse(env["BORE_S3_ENDPOINT"])
        assert s3.hostname == "minio" and f":{s3.port}" == arg(minio_cmd, "--address")
        assert s3.port in host_ports("minio")
        assert (env["AWS_ACCESS_KEY_ID"], env["AWS_SECRET_ACCESS_KEY"]) == \
            (minio["MINIO_ROOT_USER"], minio["MINIO_ROOT_PASSWORD"])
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
