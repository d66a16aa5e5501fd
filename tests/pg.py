"""A throw-away PostgreSQL server for the catalog tests.

``BORE_TEST_PG_URL`` (any SQLAlchemy URL of a server where the user may CREATE DATABASE) is used when
set. Otherwise, when Debian's PostgreSQL binaries are installed (``initdb``, ``pg_ctl``), a server is
started on 127.0.0.1 in a temporary folder for the test session and stopped after it (as the
``postgres`` user when the tests run as root, since PostgreSQL refuses to run as root), its superuser
``bore`` with a fresh random password (``pipelines.dagster.celery_local.local_postgres``: the same
server the loopback Celery deployment starts). When neither is possible the PostgreSQL tests are
skipped with the reason.
"""
from __future__ import annotations

import glob
import shutil
from contextlib import contextmanager
from typing import Iterator, Optional

from pipelines.settings import get_settings


def _bin(name: str) -> Optional[str]:
    found = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return found[-1] if found else shutil.which(name)


@contextmanager
def local_server() -> Iterator[tuple[Optional[str], str]]:
    """Yields (url or None, why not)."""
    url = get_settings().test_pg_url  # BORE_TEST_PG_URL, read with every other setting
    if url:
        yield url, ""
        return
    initdb, pg_ctl = _bin("initdb"), _bin("pg_ctl")
    if not initdb or not pg_ctl:
        yield None, "no BORE_TEST_PG_URL and no PostgreSQL binaries (apt-get install postgresql)"
        return
    try:
        import psycopg  # noqa: F401
    except ImportError:
        yield None, "psycopg is not installed"
        return
    try:
        from pipelines.dagster.celery_local import local_postgres

        server = local_postgres(max_connections=100)
        url = server.__enter__()
    except RuntimeError as exc:
        yield None, str(exc)
        return
    try:
        yield url, ""
    finally:
        server.__exit__(None, None, None)


def fresh_database(server_url: str, name: str) -> str:
    """Create an empty database ``name`` on the server; returns its URL (the loopback cluster's helper)."""
    from pipelines.dagster.celery_local import create_database

    return create_database(server_url, name)
