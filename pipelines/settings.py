"""The service's settings: every ``BORE_*`` environment variable is read here, and only here.

======================================  ===============================  ==================================================
variable                                default                          what it sets
======================================  ===============================  ==================================================
``BORE_STORE``                          ``./bore-store``                 the store: a folder, or ``s3://bucket/prefix``
``BORE_INBOX``                          ``./inbox``                      the folder the trolley drops complete runs into
``BORE_CATALOG_URL``                    SQLite in the store              the run catalog (any SQLAlchemy URL)
``BORE_CONFIG``                         the defaults                     JSON file of stage settings (``pipelines.config``)
``BORE_LIMITS``                         ``STORE/limits.toml``, else the  the maintenance limits (TOML: watch/warning/limit)
                                        packaged example
``BORE_S3_ENDPOINT``                    AWS                              S3-compatible endpoint, e.g. ``http://minio:9000``
``BORE_READ_ONLY``                      off                              this process holds reader credentials (the
                                                                         planner's): commands that read never migrate,
                                                                         mark or refresh anything; commands that write
                                                                         refuse at once (docs/security.md)
``BORE_CATALOG_READER_PASSWORD``        none                             the password ``bore deploy catalog`` gives the
                                                                         catalog's reader role ``bore_reader``
``BORE_DEBUG``                          off                              show tracebacks of unexpected errors
``BORE_CELERY_BROKER``                  ``redis://localhost:6379/0``     the Celery broker (``.[distributed]``,
                                                                         ``pipelines.dagster.celery_jobs``)
``BORE_CELERY_BACKEND``                 ``redis://localhost:6379/1``     the Celery result backend
``BORE_CELERY_VISIBILITY_TIMEOUT_S``    900                              a run whose worker died is redelivered this long
                                                                         after it was taken (must exceed the longest run)
``BORE_TEST_PG_URL``                    a throw-away server              PostgreSQL for the tests (``tests/pg.py``)
``AWS_REGION``                          ``us-east-1``                    the S3 region (also ``AWS_DEFAULT_REGION``); the
                                                                         credentials pyarrow reads itself (``AWS_*``)
======================================  ===============================  ==================================================

Front ends take a :class:`Settings` (``get_settings()`` reads the environment) and pass explicit
values down: ``storage/`` and ``analytics/`` never read the environment. A command-line option
overrides its setting (``--store`` over ``BORE_STORE``, ...).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Mapping

from analytics.errors import ConfigError

if TYPE_CHECKING:
    from storage.base import BoreStore
    from storage.catalog import Catalog

#: variable name -> Settings field
VARIABLES = {
    "BORE_STORE": "store", "BORE_INBOX": "inbox", "BORE_CATALOG_URL": "catalog_url",
    "BORE_CONFIG": "config_path", "BORE_LIMITS": "limits_path", "BORE_S3_ENDPOINT": "s3_endpoint",
    "BORE_DEBUG": "debug", "BORE_TEST_PG_URL": "test_pg_url", "BORE_READ_ONLY": "read_only",
    "BORE_CATALOG_READER_PASSWORD": "catalog_reader_password",
    "BORE_CELERY_BROKER": "celery_broker", "BORE_CELERY_BACKEND": "celery_backend",
    "BORE_CELERY_VISIBILITY_TIMEOUT_S": "celery_visibility_timeout_s",
    "AWS_DEFAULT_REGION": "s3_region", "AWS_REGION": "s3_region",   # the later one wins
}
_FALSE = {"", "0", "false", "no", "off"}
_POSITIVE_FLOATS = {"celery_visibility_timeout_s"}
_BOOLS = {"debug", "read_only"}


def _positive_float(var: str, raw: str) -> float:
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not value > 0 or value == float("inf"):
        raise ConfigError(f"expected a positive number of seconds, got {raw!r}", field=var)
    return value


@dataclass(frozen=True)
class Settings:
    """Where things are, and how the service behaves. Empty variables count as unset."""

    store: str = "bore-store"
    inbox: str = "inbox"
    catalog_url: str | None = None
    config_path: str | None = None
    limits_path: str | None = None
    s3_endpoint: str | None = None
    s3_region: str = "us-east-1"
    debug: bool = False
    read_only: bool = False
    catalog_reader_password: str | None = field(default=None, repr=False)
    test_pg_url: str | None = None
    celery_broker: str = "redis://localhost:6379/0"
    celery_backend: str = "redis://localhost:6379/1"
    celery_visibility_timeout_s: float = 900.0

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "Settings":
        env = os.environ if environ is None else environ
        values: dict = {}
        for var, name in VARIABLES.items():
            raw = env.get(var)
            if raw is None or raw == "":
                continue
            if name in _BOOLS:
                values[name] = raw.strip().lower() not in _FALSE
            elif name in _POSITIVE_FLOATS:
                values[name] = _positive_float(var, raw)
            else:
                values[name] = raw
        return cls(**values)


def get_settings() -> Settings:
    """The settings of this process's environment."""
    return Settings.from_env()


def store_location(location: str | os.PathLike | None, settings: Settings | None = None) -> str:
    """``location``, else the settings' store; a ``s3:/x`` that went through ``pathlib`` is repaired."""
    loc = str(location) if location is not None else (settings or get_settings()).store
    if loc.startswith("s3:/") and not loc.startswith("s3://"):
        loc = "s3://" + loc[len("s3:/"):]
    return loc


def open_store(location: str | os.PathLike | None = None, settings: Settings | None = None) -> "BoreStore":
    """The store at ``location`` (default: the settings' ``store``)."""
    from storage.open import open_store as _open_store  # DuckDB: only for a command that opens a store

    s = settings or get_settings()
    return _open_store(store_location(location, s), s3_endpoint=s.s3_endpoint, s3_region=s.s3_region)


def open_catalog(store: "BoreStore | str | os.PathLike | None", settings: Settings | None = None) -> "Catalog":
    """The run catalog: the settings' ``catalog_url``, else SQLite in the store folder."""
    # deferred: SQLAlchemy costs ~0.2 s to import, and commands without a catalog (query) need not pay it
    from storage.catalog import Catalog

    s = settings or get_settings()
    root = store_location(store, s) if store is None or isinstance(store, (str, os.PathLike)) else store.root
    return Catalog(s.catalog_url, store_root=root, read_only=s.read_only)
