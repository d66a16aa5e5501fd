"""The run catalog's database: the engine (SQLite or any SQLAlchemy URL), its schema migrations,
and write transactions that never lose a race.

**Concurrent writers.** Several ingests may write the same catalog rows at once (two ingests of the
same new run, the Dagster sensors beside ``bore ingest``). Every write is one transaction run by
:func:`write_transaction`:

- on SQLite it begins ``BEGIN IMMEDIATE`` (the write lock is taken at the start, so a transaction
  never fails half-way when another writer committed since it read) and waits up to 30 s for the
  lock (``busy_timeout``); readers never wait (WAL);
- on PostgreSQL an insert that lost a race (``UNIQUE`` violation: the other writer inserted the same
  run, launcher or campaign first) or a serialisation failure or deadlock is rolled back and the
  whole transaction is run again, seeing the winner's row — so "insert if missing" is an upsert;
- the same retry covers SQLite's rare "database is locked" after the busy timeout.

**Readers.** On PostgreSQL the migrations create the role :data:`READER_ROLE` (``bore_reader``,
``NOLOGIN`` until :func:`set_reader_password` gives it a password) with ``SELECT`` on every table of
the catalog and nothing else (:func:`grant_reader`). A catalog opened ``read_only`` (what reader
credentials need) is never migrated and never written: :func:`check_revision` refuses one that is
not at this version's head, and a write is refused before it reaches the database
(:func:`refuse_write`). A write the database refuses for want of privilege ends as one line naming
the role (:func:`write_transaction`).
"""
from __future__ import annotations

import math
import os
import random
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Optional, TypeVar

from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, IntegrityError, OperationalError
from sqlalchemy.orm import Session

from analytics.errors import StoreError

__all__ = ["HEAD_REVISION", "MIGRATIONS", "READER_ROLE", "check_revision", "default_catalog_url", "finite",
           "grant_reader", "json_safe", "make_engine", "refuse_write", "set_reader_password", "upgrade", "utcnow",
           "utc", "write_transaction"]

MIGRATIONS = Path(__file__).with_name("migrations")

#: The newest migration in storage/migrations/versions (a test checks it is Alembic's head). A
#: catalog already there is opened without importing Alembic (a fifth of a second per CLI call).
HEAD_REVISION = "0006"

#: The PostgreSQL role that may only read the catalog (migration 0006 creates it).
READER_ROLE = "bore_reader"

#: How many times a write transaction that lost a race is run again.
WRITE_RETRIES = 8

T = TypeVar("T")


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def utc(value: Optional[datetime]) -> Optional[datetime]:
    """SQLite hands timestamps back naive; they were written in UTC."""
    if value is not None and value.tzinfo is None:
        return value.replace(tzinfo=timezone.utc)
    return value


def default_catalog_url(store_root: str | os.PathLike | None) -> str:
    """The catalog's URL when none is given: SQLite in the store folder (``STORE/catalog.sqlite``,
    the folder is created). A store on object storage has no folder for it: the catalog then needs a
    database URL (``$BORE_CATALOG_URL``)."""
    if store_root is None:
        raise StoreError("the catalog needs a database URL or a store folder", field="BORE_CATALOG_URL")
    if str(store_root).startswith("s3:/"):
        raise StoreError(f"a store on object storage ({store_root}) needs the catalog's database URL",
                         field="BORE_CATALOG_URL")
    root = Path(store_root).absolute()
    root.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{root / 'catalog.sqlite'}"


def json_safe(value: Any) -> Any:
    """``value`` as JSON can hold it: NaN and infinities become None, NumPy scalars Python ones,
    tuples lists, anything else unknown its ``str``."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # a NumPy scalar
        return json_safe(value.item())
    return str(value)


def finite(x) -> Optional[float]:
    return None if x is None or not math.isfinite(float(x)) else float(x)


def _sqlite_connect(dbapi_conn, _record) -> None:
    dbapi_conn.isolation_level = None  # the driver opens no transaction itself: _sqlite_begin does
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()


def _sqlite_begin(conn) -> None:
    conn.exec_driver_sql("BEGIN IMMEDIATE" if conn.get_execution_options().get("bore_write") else "BEGIN")


def make_engine(url: str) -> tuple[Engine, Engine]:
    """(engine, write engine) for ``url``: the write engine's transactions are the ones
    :func:`write_transaction` runs (``BEGIN IMMEDIATE`` on SQLite)."""
    kwargs: dict = {"future": True}
    if url.startswith("sqlite"):
        kwargs["connect_args"] = {"timeout": 30}
    engine = create_engine(url, **kwargs)
    if engine.dialect.name == "sqlite":
        event.listen(engine, "connect", _sqlite_connect)
        event.listen(engine, "begin", _sqlite_begin)
    return engine, engine.execution_options(bore_write=True)


def _lost_race(exc: DBAPIError) -> bool:
    """An error that running the transaction again resolves: a duplicate insert, a serialisation
    failure or deadlock (PostgreSQL), a locked database (SQLite)."""
    if isinstance(exc, IntegrityError):
        return True
    code = _sqlstate(exc)
    if code in ("40001", "40P01", "23505"):
        return True
    return isinstance(exc, OperationalError) and "locked" in str(exc).lower()


def _sqlstate(exc: DBAPIError) -> str | None:
    orig = getattr(exc, "orig", None)
    return getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)


def permission_error(exc: DBAPIError, engine: Engine) -> StoreError | None:
    """A one-line StoreError for a statement PostgreSQL refused for want of privilege (42501
    insufficient_privilege; a DROP: must be owner), None for any other error."""
    if _sqlstate(exc) != "42501":
        return None
    role = engine.url.username or "this role"
    return StoreError(f"role {role} may not write the catalog ({str(exc.orig).splitlines()[0]}): reader "
                      "credentials only read; writing needs the writer's (BORE_READ_ONLY=1 keeps reading commands "
                      "from trying)", file=engine.url.render_as_string(hide_password=True))


def refuse_write(engine: Engine) -> None:
    """Raise: the catalog was opened read-only (``BORE_READ_ONLY``, reader credentials)."""
    raise StoreError("the catalog is open read-only (BORE_READ_ONLY is set: reader credentials); this needs the "
                     "writer's credentials, where the workers run", file=engine.url.render_as_string(hide_password=True))


def write_transaction(write_engine: Engine, fn: Callable[[Session], T]) -> T:
    """Run ``fn(session)`` in one write transaction and commit; a transaction that lost a race to
    another writer is rolled back and run again (up to :data:`WRITE_RETRIES` times). One refused for
    want of privilege (reader credentials) raises a one-line StoreError."""
    for attempt in range(WRITE_RETRIES + 1):
        try:
            with Session(write_engine, expire_on_commit=False) as s, s.begin():
                return fn(s)
        except DBAPIError as exc:
            denied = permission_error(exc, write_engine)
            if denied is not None:
                raise denied from None
            if attempt == WRITE_RETRIES or not _lost_race(exc):
                raise
            time.sleep(random.uniform(0.005, 0.05) * (attempt + 1))
    raise AssertionError("unreachable")


def _current_revision(engine: Engine) -> str | None:
    from sqlalchemy import inspect as sa_inspect

    with engine.connect() as conn:
        if not sa_inspect(conn).has_table("alembic_version"):
            return None
        return conn.exec_driver_sql("SELECT version_num FROM alembic_version").scalar()


def upgrade(engine: Engine) -> None:
    """Apply the shipped Alembic migrations up to head (no-op when current). One migrator at a time:
    an advisory lock on PostgreSQL, the write lock (``BEGIN IMMEDIATE``) on SQLite."""
    if _current_revision(engine) == HEAD_REVISION:
        return
    from alembic import command
    from alembic.config import Config
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    head = ScriptDirectory.from_config(cfg).get_current_head()
    with engine.connect() as conn:
        if MigrationContext.configure(conn).get_current_revision() == head:
            return
    with engine.execution_options(bore_write=True).begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.exec_driver_sql("SELECT pg_advisory_xact_lock(74616001)")
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")


def check_revision(engine: Engine) -> None:
    """A catalog opened read-only must be at this version's head (no migration can run on reader
    credentials): else a one-line StoreError saying who migrates it."""
    have = _current_revision(engine)
    if have != HEAD_REVISION:
        raise StoreError(f"the catalog is at revision {have or 'none (empty database)'}, this version of bore reads "
                         f"revision {HEAD_REVISION}: a writer migrates it on open ('bore deploy catalog', or any "
                         "'bore ingest' with the writer's credentials); reader credentials cannot",
                         file=engine.url.render_as_string(hide_password=True))


_GRANT_READER = """
DO $bore$
BEGIN
  IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = '{role}') THEN
    IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = current_user AND (rolsuper OR rolcreaterole)) THEN
      RAISE NOTICE 'role {role} does not exist and % may not create roles: no reader role', current_user;
      RETURN;
    END IF;
    BEGIN
      CREATE ROLE {role} NOLOGIN;
    EXCEPTION WHEN duplicate_object OR unique_violation THEN
      NULL;  -- created meanwhile by the migration of another catalog on the same server
    END;
  END IF;
  EXECUTE format('GRANT CONNECT ON DATABASE %I TO {role}', current_database());
  EXECUTE format('GRANT USAGE ON SCHEMA %I TO {role}', current_schema());
  EXECUTE format('GRANT SELECT ON ALL TABLES IN SCHEMA %I TO {role}', current_schema());
  EXECUTE format('ALTER DEFAULT PRIVILEGES IN SCHEMA %I GRANT SELECT ON TABLES TO {role}', current_schema());
END
$bore$;
"""


def grant_reader(conn, role: str = READER_ROLE) -> bool:
    """On PostgreSQL: create ``role`` (``NOLOGIN``) when missing and the connected role may create
    roles, and give it CONNECT on this database, USAGE on the catalog's schema, SELECT on every table
    in it now and on those this role creates later (default privileges) - and nothing else: no
    INSERT, UPDATE, DELETE, TRUNCATE, no CREATE, not the tables' owner (so no DROP or ALTER).
    Idempotent; migration 0006 runs it. Returns whether the role exists afterwards (False on
    SQLite, which has no roles)."""
    from sqlalchemy import text  # text(): SQLAlchemy escapes the '%' of format() for the driver

    if conn.dialect.name != "postgresql":
        return False
    conn.execute(text(_GRANT_READER.replace("{role}", role)))
    return bool(conn.execute(text("SELECT 1 FROM pg_roles WHERE rolname = :r"), {"r": role}).scalar())


def set_reader_password(engine: Engine, password: str, role: str = READER_ROLE) -> None:
    """Let ``role`` log in with ``password`` (``ALTER ROLE ... LOGIN PASSWORD``; PostgreSQL stores
    its SCRAM verifier). The password is bound as a parameter, never spliced into SQL text."""
    from sqlalchemy import text

    if not password:
        raise StoreError("expected the reader's password, got an empty one", field="BORE_CATALOG_READER_PASSWORD")
    with engine.begin() as conn:
        if not grant_reader(conn, role):
            raise StoreError(f"role {role} does not exist and role {engine.url.username} may not create it "
                             "(needs CREATEROLE): create it as a superuser, then run this again",
                             file=engine.url.render_as_string(hide_password=True))
        conn.execute(text("SELECT set_config('bore.reader_password', :pw, true)"), {"pw": password})
        conn.execute(text(
            "DO $bore$ BEGIN EXECUTE format('ALTER ROLE %I WITH LOGIN PASSWORD %L', "
            f"'{role}', current_setting('bore.reader_password')); END $bore$"))
