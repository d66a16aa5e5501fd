"""Where the service keeps its results.

Modules, by what they hold:

* :mod:`storage.base` the store interface ``BoreStore`` and the code both stores share (its read side,
  the views and ``query``: :mod:`storage.querying`; where things are: :mod:`storage.layout`)
* :mod:`storage.manifest` the committed state both stores keep, and the operations a commit replays
* :mod:`storage.store` the folder store ``Store`` (its ``bore.duckdb`` in :mod:`storage.userdb`);
  :mod:`storage.objectstore` the S3 store ``ObjectStore`` (its conditional PUTs: :mod:`storage.s3cas`)
* :mod:`storage.lease` who holds a run's processing or a launcher's refresh, and the refresh leases
* :mod:`storage.sandbox` read-only SQL: the statements allowed and the locked-down DuckDB connection
* :mod:`storage.ids` the id policy and the reversible folder encoding
* :mod:`storage.open` ``open_store(location)``: the one or the other, by location
* :mod:`storage.views` every dataset's columns and the views' SQL as plain text (no pyarrow: what
  ``bore query`` needs); :mod:`storage.tables`, :mod:`storage.fleet` the datasets' Arrow schemas
* :mod:`storage.files` atomic file writes and safe path components
* :mod:`storage.catalog` (models in :mod:`storage.catalog_models`, migrations in ``storage/migrations``)
  the run catalog

Nothing here reads the environment: locations and URLs are passed in (pipelines/settings.py reads
``BORE_*``). ``from storage import open_store`` works; it is loaded on first use (PEP 562), so that
importing a light module such as ``storage.files`` does not load pyarrow.
"""
from __future__ import annotations

__all__ = ["open_store"]


def __getattr__(name: str):
    if name == "open_store":
        from .open import open_store

        return open_store
    raise AttributeError(f"module 'storage' has no attribute {name!r}")
