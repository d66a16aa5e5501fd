"""The planner's side reads with credentials that cannot write (issue 23), on Debian's PostgreSQL
started on loopback: the compose deployment's init script (deploy/postgres-init.sh) as the postgres
image runs it, the writer role ``bore`` migrating the catalog (migration 0006 creates the reader role
``bore_reader``), ``bore deploy catalog`` giving the reader its password; then every ``bore query``,
``bore report``, ``bore plan``, ``bore runs`` and ``bore alerts`` the README and docs/ show, run with
the reader's credentials and ``BORE_READ_ONLY=1``, answers and changes nothing, and every write the
reader tries fails with one clear line."""
from __future__ import annotations

import glob
import os
import re
import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError
from typer.testing import CliRunner

from analytics.errors import StoreError
from pipelines.cli import app
from pipelines.service import ingest_runs, sync_alerts
from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.catalog import Catalog
from storage.catalog_db import READER_ROLE
from storage.store import Store

pytestmark = pytest.mark.postgres

ROOT = Path(__file__).resolve().parents[1]
SCAN = ScanConfig(n_frames=60, points_per_frame=800)
READ_COMMANDS = ("query", "report", "plan", "runs", "alerts")


def documented_commands() -> list[list[str]]:
    """Every ``bore query|report|plan|runs|alerts ...`` in a code block of README.md and docs/*.md
    (``.venv/bin/bore`` too; continued lines and multi-line quoted SQL joined), as arguments;
    ``bore alerts ack`` (a write) left out."""
    out = []
    for doc in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        lines, in_code, i = doc.read_text().splitlines(), False, 0
        while i < len(lines):
            line = lines[i]
            if line.lstrip().startswith("```"):
                in_code = not in_code
            elif in_code and re.match(r"\s*(\.venv/bin/)?bore (" + "|".join(READ_COMMANDS) + r")\b", line):
                cmd = line
                while True:
                    try:
                        args = shlex.split(cmd.replace("\\\n", " "), comments=True)
                        break
                    except ValueError:  # a quote still open: the SQL goes on on the next line
                        i += 1
                        cmd += "\n" + lines[i]
                while cmd.rstrip().endswith("\\"):
                    i += 1
                    cmd = cmd.rstrip()[:-1] + " " + lines[i]
                    args = shlex.split(cmd, comments=True)
                if args[1:3] != ["alerts", "ack"]:
                    out.append(args[1:])
            i += 1
    return out


def _pg_bin(name: str) -> str:
    return sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))[-1]


@pytest.fixture(scope="module")
def deployment(tmp_path_factory, launcher):
    from pipelines.dagster.celery_local import local_postgres, new_secret, socket_dir, unavailable

    why = unavailable()
    if why and "redis" not in why and "dagster_celery" not in why:
        pytest.skip(why)
    root = tmp_path_factory.mktemp("reader")
    with local_postgres(superuser="postgres") as admin_url:
        port = admin_url.rsplit(":", 1)[1].split("/")[0]
        writer_pw, reader_pw = new_secret(), new_secret()
        # first start of the compose PostgreSQL: the image runs the init script as its superuser
        r = subprocess.run(["bash", str(ROOT / "deploy" / "postgres-init.sh")], capture_output=True, text=True,
                           timeout=120, env={**os.environ, "POSTGRES_USER": "postgres", "BORE_PG_PASSWORD": writer_pw,
                                             "PGHOST": socket_dir(admin_url), "PGPORT": port,
                                             "PATH": f"{Path(_pg_bin('psql')).parent}:{os.environ['PATH']}"})
        assert r.returncode == 0, r.stderr
        base = f"127.0.0.1:{port}"
        writer = f"postgresql+psycopg://bore:{writer_pw}@{base}/bore_catalog"
        reader = f"postgresql+psycopg://{READER_ROLE}:{reader_pw}@{base}/bore_catalog"
        # the writers ingest (the first open migrates: migration 0006 creates the reader role)
        paths = [save_run(simulate_run(launcher, sh, np.random.default_rng([5, sh]), SCAN), root / "runs" / f"r{sh}")
                 for sh in (0, 300, 600, 900)]
        store = Store(root / "store")
        catalog = Catalog(writer)
        assert ingest_runs(paths, store, catalog).n_failed == 0
        sync_alerts(store, catalog, ["L01"])
        # one more run stored without a refresh: launcher L01 is stale for the planner's report
        late = save_run(simulate_run(launcher, 1200, np.random.default_rng(12), SCAN), root / "runs" / "r1200")
        assert ingest_runs([late], store, catalog, refresh=False).n_failed == 0
        # `bore deploy catalog`, as the compose 'catalog' service runs it
        res = CliRunner().invoke(app, ["deploy", "catalog"],
                                 env={"BORE_CATALOG_URL": writer, "BORE_CATALOG_READER_PASSWORD": reader_pw})
        assert res.exit_code == 0, res.output
        assert reader_pw not in res.output and writer_pw not in res.output
        yield {"admin": admin_url, "writer": writer, "reader": reader, "store": store, "catalog": catalog,
               "root": root, "base": base}
        catalog.close()


def reader_env(d) -> dict:
    return {"BORE_READ_ONLY": "1", "BORE_CATALOG_URL": d["reader"], "BORE_STORE": str(d["store"].root)}


def snapshot(folder: Path) -> dict:
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns) for p in folder.rglob("*")}


def catalog_state(d) -> list:
    eng = create_engine(d["writer"])
    with eng.connect() as c:
        rows = [tuple(r) for t in ("inspection_runs", "alerts", "launchers", "campaigns", "alembic_version")
                for r in c.execute(text(f"SELECT * FROM {t} ORDER BY 1"))]
    eng.dispose()
    return rows


def test_the_roles_the_init_script_and_the_migrations_make(deployment):
    from pipelines.dagster.celery_local import new_secret

    d, other_pw = deployment, new_secret()
    admin = create_engine(d["admin"])
    with admin.connect() as c:
        roles = {r.rolname: r for r in c.execute(text(
            "SELECT rolname, rolsuper, rolcreaterole, rolcreatedb, rolcanlogin FROM pg_roles WHERE rolname IN "
            "('bore', :r)"), {"r": READER_ROLE})}
        c.execute(text(f"CREATE ROLE someone_else LOGIN PASSWORD '{other_pw}'"))
        c.commit()
    admin.dispose()
    assert not roles["bore"].rolsuper and roles["bore"].rolcreaterole and not roles["bore"].rolcreatedb
    assert not any((roles[READER_ROLE].rolsuper, roles[READER_ROLE].rolcreaterole, roles[READER_ROLE].rolcreatedb))
    assert roles[READER_ROLE].rolcanlogin
    # the reader reaches the catalog only: not Dagster's database; other roles neither
    for url, db in ((d["reader"], "dagster"),
                    (f"postgresql+psycopg://someone_else:{other_pw}@{d['base']}/bore_catalog", "bore_catalog")):
        eng = create_engine(url.rsplit("/", 1)[0] + f"/{db}")
        with pytest.raises(DBAPIError, match=f'permission denied for database "?{db}"?'):
            eng.connect()
        eng.dispose()
    # a wrong password is refused
    eng = create_engine(make_url(d["reader"]).set(password=new_secret()))
    with pytest.raises(DBAPIError, match="password authentication failed"):
        eng.connect()
    eng.dispose()


@pytest.mark.parametrize("sql, refused", [
    ("INSERT INTO launchers (launcher_id, first_seen_at) VALUES ('X', now())", "permission denied for table launchers"),
    ("UPDATE inspection_runs SET status = 'failed'", "permission denied for table inspection_runs"),
    ("DELETE FROM alerts", "permission denied for table alerts"),
    ("DROP TABLE inspection_runs", "must be owner of table inspection_runs"),
    ("TRUNCATE alerts", "permission denied for table alerts"),
    ("CREATE TABLE mine (x int)", "permission denied for schema public"),
    ("ALTER TABLE alerts ADD COLUMN x int", "must be owner of table alerts"),
])
def test_the_reader_cannot_write(deployment, sql, refused):
    eng = create_engine(deployment["reader"])
    with eng.connect() as c:
        assert c.execute(text("SELECT count(*) FROM inspection_runs")).scalar() == 5  # it reads
        with pytest.raises(DBAPIError, match=refused):
            c.execute(text(sql))
    eng.dispose()


def test_every_documented_read_command_runs_with_the_reader_and_writes_nothing(deployment, tmp_path):
    d = deployment
    commands = documented_commands()
    kinds = {c[0] for c in commands}
    assert {"query", "report", "plan"} <= kinds, f"the docs show too few commands: {commands}"
    # an attempt whose process is gone: any writer's open marks it interrupted; the reader must not
    eng = create_engine(d["writer"])
    with eng.begin() as c:
        c.execute(text("UPDATE inspection_runs SET last_attempt_status = 'processing', owner = :o, "
                       "lease_expires_at = now() - interval '1 hour' WHERE shot_count = 0"),
                  {"o": "elsewhere:1:1"})
    eng.dispose()
    store_before, catalog_before = snapshot(d["store"].root), catalog_state(d)
    runner, env = CliRunner(), reader_env(d)
    for args in commands:
        args = [str(d["store"].root) if i and args[i - 1] == "--store" else a for i, a in enumerate(args)]
        args = [str(tmp_path / a) if i and args[i - 1] == "--out" else a for i, a in enumerate(args)]
        res = runner.invoke(app, args, env=env)
        assert res.exit_code == 0, f"bore {shlex.join(args)}: {res.output}"
        assert res.output.strip()
        if args[0] == "report":
            assert "BORE_READ_ONLY is set, so they are not refreshed" in res.output
            html = Path(res.output.strip().splitlines()[-1].split(": ", 1)[1]).read_text()
            assert "STALE" in html and "L01-001200" in html  # said in the report too; the new run listed
    for args in (["runs"], ["alerts", "--all"], ["plan", "--format", "csv"]):
        res = runner.invoke(app, args, env=env)
        assert res.exit_code == 0, res.output
    assert snapshot(d["store"].root) == store_before  # not a file of the store created or touched
    assert catalog_state(d) == catalog_before  # not a row of the catalog


def test_writes_with_reader_credentials_end_in_one_clear_line(deployment, small_run):
    d = deployment
    runner, env = CliRunner(), reader_env(d)
    before = catalog_state(d)
    for args, said in ((["alerts", "ack", "1", "--note", "booked"], "bore alerts ack writes the store and the catalog"),
                       (["ingest", str(small_run)], "bore ingest writes the store and the catalog"),
                       (["refresh"], "bore refresh writes")):
        res = runner.invoke(app, args, env=env)
        assert res.exit_code == 2 and said in res.output and "BORE_READ_ONLY" in res.output, res.output
        assert len(res.output.strip().splitlines()) == 1 and "Traceback" not in res.output
    # without BORE_READ_ONLY the database itself refuses (here already the open, which marks the attempt
    # the test before planted as interrupted), named in one line (never the password)
    res = runner.invoke(app, ["alerts", "ack", "1", "--note", "booked"],
                        env={**env, "BORE_READ_ONLY": ""})
    assert res.exit_code == 2, res.output
    assert f"role {READER_ROLE} may not write the catalog (permission denied for table " in res.output
    assert len(res.output.strip().splitlines()) == 1
    assert d["reader"].split(":")[2].split("@")[0] not in res.output
    assert catalog_state(d) == before
    # the library refuses before the database is asked
    cat = Catalog(d["reader"], read_only=True)
    with pytest.raises(StoreError, match="open read-only"):
        cat.acknowledge(1, "someone", "note")
    cat.close()


def test_a_reader_never_migrates(deployment):
    """A catalog behind this version's head: a reader says who migrates it, and leaves it as it is."""
    d = deployment
    admin = create_engine(d["admin"].rsplit("/", 1)[0] + "/bore_catalog", isolation_level="AUTOCOMMIT")
    with admin.connect() as c:
        c.execute(text("UPDATE alembic_version SET version_num = '0005'"))
    try:
        with pytest.raises(StoreError, match="at revision 0005, this version of bore reads revision 0006: a writer "
                                             "migrates it"):
            Catalog(d["reader"], read_only=True)
        # without BORE_READ_ONLY the migration is tried and refused by the database, in one line
        with pytest.raises(StoreError, match=f"role {READER_ROLE} may not write the catalog"):
            Catalog(d["reader"])
    finally:
        with admin.connect() as c:
            c.execute(text("UPDATE alembic_version SET version_num = '0006'"))
        admin.dispose()


def test_documented_commands_are_found():
    """The extraction itself: the README's multi-line queries come out whole."""
    cmds = documented_commands()
    multi = [c for c in cmds if c[0] == "query" and "\n" in c[-1]]
    assert multi and all(c[-1].strip().upper().startswith(("SELECT", "WITH")) for c in cmds if c[0] == "query")
    assert not any(c[:2] == ["alerts", "ack"] for c in cmds)
