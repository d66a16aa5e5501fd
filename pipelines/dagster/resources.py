"""The one resource: where the store, the inbox and the catalog are, and the settings files.
Built from ``pipelines.settings`` (every ``BORE_*`` variable is read there, once); the store and the
catalog are opened through ``pipelines.settings.open_store`` / ``open_catalog``."""
# no `from __future__ import annotations`: Dagster reads the context/config/resource annotations
import dataclasses
import threading
from pathlib import Path
from typing import Optional

import dagster as dg

from pipelines.checks import CheckThresholds
from pipelines.config import load_pipeline_config
from pipelines.settings import get_settings, open_catalog, open_store


_CATALOGS: dict = {}
_CATALOGS_LOCK = threading.Lock()


def _cached_catalog(url, root, read_only, open_new):
    """One catalog per (url, store, read-only) per process: a long-lived process (a Celery worker, the
    warm run worker, the code server's sensors) opens it, and migrates it, once, not at every step.
    Every later use marks interrupted the attempts whose holder is gone, as an open does."""
    key = (url, str(root), read_only)
    with _CATALOGS_LOCK:
        cat = _CATALOGS.get(key)
        if cat is None:
            cat = _CATALOGS[key] = open_new()
            return cat
    if not read_only:
        cat.mark_interrupted()
    return cat


class BoreResource(dg.ConfigurableResource):
    """Store (folder or ``s3://bucket/prefix``), inbox, catalog URL (None: SQLite in the store), the
    JSON stage settings, the maintenance limits TOML, and optional overrides of the run-check
    thresholds (``pipelines.checks.CheckThresholds`` field -> value)."""

    store_dir: str = "bore-store"
    inbox_dir: str = "inbox"
    catalog_url: Optional[str] = None
    config_path: Optional[str] = None
    limits_path: Optional[str] = None
    check_thresholds: dict[str, float] = {}

    @classmethod
    def from_settings(cls, settings=None) -> "BoreResource":
        s = settings or get_settings()
        return cls(store_dir=str(s.store), inbox_dir=str(s.inbox), catalog_url=s.catalog_url,
                   config_path=s.config_path, limits_path=s.limits_path)

    def settings(self):
        """The process settings with this resource's locations in place of the environment's."""
        return dataclasses.replace(get_settings(), store=self.store_dir, inbox=self.inbox_dir,
                                   catalog_url=self.catalog_url, config_path=self.config_path,
                                   limits_path=self.limits_path)

    def store(self):
        return open_store(self.store_dir, settings=self.settings())

    def catalog(self, store=None):
        # the store's location is enough (SQLite in a store folder): no need to open an S3 store for it
        where, s = (store if store is not None else self.store_dir), self.settings()
        root = where if isinstance(where, (str, Path)) else where.root
        return _cached_catalog(s.catalog_url, root, s.read_only, lambda: open_catalog(where, settings=s))

    def pipeline_config(self):
        """The stage settings (``BORE_CONFIG``); ConfigError naming the file when unreadable."""
        return load_pipeline_config(self.config_path)

    def thresholds(self):
        return CheckThresholds(**self.check_thresholds)

    def run_path(self, run_id: str, catalog=None) -> Path:
        """The run's folder: where the catalog saw it, else ``INBOX/run_id``."""
        row = (catalog or self.catalog()).run(run_id)
        if row and row.get("source_path") and Path(row["source_path"]).is_dir():
            return Path(row["source_path"])
        return Path(self.inbox_dir).absolute() / run_id
