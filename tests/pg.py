"""A throw-away PostgreSQL server for the catalog tests.

``BORE_TEST_PG_URL`` (any SQLAlchemy URL of a server where the user may CREATE DATABASE) is used when
set. Otherwise, when Debian's PostgreSQL binaries are installed (``initdb``, ``pg_ctl``), a server is
started on 127.0.0.1 in a temporary folder for the test session and stopped after it (as the
``postgres`` user when the tests run as root, since PostgreSQL refuses to run as root). When neither
is possible the PostgreSQL tests are skipped with the reason.
"""
from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from contextlib import contextmanager
from typing import Iterator, Optional

from pipelines.settings import get_settings


def _bin(name: str) -> Optional[str]:
    found = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return found[-1] if found else shutil.which(name)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    prefix: list[str] = []
    if os.geteuid() == 0:
        import pwd

        try:
            pwd.getpwnam("postgres")
        except KeyError:
            yield None, "running as root and there is no 'postgres' user to run the server as"
            return
        prefix = ["runuser", "-u", "postgres", "--"]
    root = tempfile.mkdtemp(prefix="bore-pg-")
    data = os.path.join(root, "data")
    port = _free_port()
    started = False
    try:
        if prefix:
            shutil.chown(root, "postgres")
        run = lambda args: subprocess.run(prefix + args, capture_output=True, text=True, timeout=120)  # noqa: E731
        r = run([initdb, "-D", data, "-A", "trust", "-U", "bore", "-E", "UTF8", "--no-sync"])
        if r.returncode:
            yield None, f"initdb failed: {r.stderr.strip().splitlines()[-1:]}"
            return
        r = run([pg_ctl, "-D", data, "-l", os.path.join(root, "log"), "-w", "-t", "60", "-o",
                 f"-h 127.0.0.1 -p {port} -k {root} -c fsync=off", "start"])
        if r.returncode:
            yield None, f"pg_ctl start failed: {r.stderr.strip() or r.stdout.strip()}"
            return
        started = True
        yield f"postgresql+psycopg://bore@127.0.0.1:{port}/postgres", ""
    finally:
        if started:
            subprocess.run(prefix + [pg_ctl, "-D", data, "-m", "fast", "-w", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(root, ignore_errors=True)


def fresh_database(server_url: str, name: str) -> str:
    """Create an empty database ``name`` on the server; returns its URL (the loopback cluster's helper)."""
    from pipelines.dagster.celery_local import create_database

    return create_database(server_url, name)
