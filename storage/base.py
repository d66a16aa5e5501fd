"""The store interface (:class:`BoreStore`) and everything the stores have in common.

Two stores implement it: the folder store (``storage.store.Store``) and the S3 object store
(``storage.objectstore.ObjectStore``). What they share lives here once: the run layout relative to
the store's root, the required-tables check, serialising tables to Parquet, reading a run's files,
the fleet-table merge, the views (their columns and :data:`VIEW_SQL`), and running a query. A store
overrides only what differs: where a key is (:meth:`BoreStore._location`), how an object is
written, opened and listed, how a run is made current or deleted, and what each view reads from
(:meth:`BoreStore._view_sources`).

Values reach SQL as bound parameters (``query(sql, params)``). The only literal built by hand is a
file path in the views' DDL, through :func:`sql_string`.
"""
from __future__ import annotations

import abc
import itertools
from contextlib import nullcontext
from pathlib import Path
from typing import Any, BinaryIO, ContextManager, Iterable, Mapping, Sequence, Union

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from analytics.errors import StoreError

from .files import path_component
from .fleet import FLEET_SCHEMAS, conform, merge_launcher_rows
from .tables import DATASETS, SCHEMAS

__all__ = ["BoreStore", "VIEW_SCHEMAS", "VIEW_SQL", "Location", "fleet_key", "parquet_bytes", "run_key",
           "sql_string"]

#: Views computed in SQL over the datasets, created after them (name -> SELECT). ``wear_trends`` and
#: ``alerts`` are fleet datasets (storage/fleet.py), filled by pipelines/fleet.py after each ingest.
VIEW_SQL: dict[str, str] = {}

#: One view per stored dataset, with exactly these columns: the per-run datasets, then the fleet ones.
VIEW_SCHEMAS: dict[str, pa.Schema] = {**SCHEMAS, **FLEET_SCHEMAS}

#: Where an object is: a ``Path`` in the folder store, a ``bucket/key`` string on S3.
Location = Union[Path, str]

#: Query parameters: a list for ``?`` / ``$1`` placeholders, a dict for ``$name``.
Params = Union[Sequence[Any], Mapping[str, Any], None]


def sql_string(value: Any) -> str:
    """``str(value)`` as a SQL string literal: in single quotes, each single quote doubled.

    The ONE place in ``storage/`` that writes a value into SQL text. It exists for the views' DDL
    (``CREATE VIEW ... FROM read_parquet('<path>')``), which cannot take bound parameters; every
    other value goes to DuckDB or SQLAlchemy as a bound parameter. Glob characters (``*?[``) in a
    path are not escaped here."""
    return "'" + str(value).replace("'", "''") + "'"


def run_key(launcher_id: str, shot_count: int, run_id: str) -> str:
    """A run's folder relative to the store's root: partitioned by launcher and shot count. The S3
    store puts each version of the run below it in ``v=<version>/``."""
    return (f"runs/launcher_id={path_component(launcher_id)}/shot_count={int(shot_count)}"
            f"/run_id={path_component(run_id)}")


def fleet_key(name: str) -> str:
    """A fleet dataset's file relative to the store's root."""
    return f"fleet/{name}.parquet"


def parquet_bytes(table: pa.Table) -> bytes:
    """``table`` as a zstd-compressed Parquet file. Only the string columns (ids, regions, status) are
    dictionary-encoded: Parquet's default tries a dictionary for every column and falls back for the
    measurements, which costs time and space (a run's deviation: 0.037 -> 0.020 s, 1.23 -> 0.89 MB)."""
    buf = pa.BufferOutputStream()
    strings = [f.name for f in table.schema if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)]
    pq.write_table(table, buf, compression="zstd", use_dictionary=strings)
    return buf.getvalue().to_pybytes()


class BoreStore(abc.ABC):
    """A store of inspection runs and fleet datasets, queried with DuckDB SQL over its views
    (``runs``, ``poses``, ``deviation``, ``straightness``, ``region_summary``, ``wear_trends``,
    ``alerts``, ``findings``, ``wear_rate_map``, ``maintenance_plan``)."""

    #: Where the store is, as users name it: the folder (``Path``) or the ``s3://bucket/prefix`` URL.
    root: Location

    # ------------------------------------------------------------------ what each store provides
    @abc.abstractmethod
    def _location(self, key: str) -> Location:
        """Where ``key`` (relative to the root, ``/``-separated) is."""

    @abc.abstractmethod
    def _exists(self, location: Location) -> bool:
        """True if the object at ``location`` exists."""

    @abc.abstractmethod
    def _open(self, location: Location) -> ContextManager[BinaryIO]:
        """The object at ``location`` opened for random-access reading."""

    @abc.abstractmethod
    def _put(self, location: Location, data: bytes) -> None:
        """Write one object whole; readers see the old or the new content, never a part."""

    @abc.abstractmethod
    def run_paths(self, run_id: str) -> list:
        """Where the current version of ``run_id`` is: one location, or none."""

    @abc.abstractmethod
    def _write_run(self, run_id: str, launcher_id: str, shot_count: int,
                   objects: Iterable[tuple[str, bytes]]) -> Location:
        """Make ``objects`` (file name, content) the current version of the run, atomically, and
        return its location."""

    @abc.abstractmethod
    def delete_run(self, run_id: str) -> bool:
        """Remove a run from the store; True if it was there."""

    @abc.abstractmethod
    def vacuum(self) -> int:
        """Remove what interrupted writes left behind; returns how many leftovers were removed."""

    @abc.abstractmethod
    def _view_sources(self, con) -> dict[str, str]:
        """For every view of :data:`VIEW_SCHEMAS`, the SQL it selects from on DuckDB connection
        ``con`` (a ``read_parquet(...)`` call, or a relation the store registered on ``con``)."""

    def _writing(self) -> ContextManager[None]:
        """Held around every write (the folder store's lock); none by default."""
        return nullcontext()

    # ------------------------------------------------------------------ runs
    def run_path(self, launcher_id: str, shot_count: int, run_id: str) -> Location:
        """Where a run with these keys is put (the S3 store adds a version below it)."""
        return self._location(run_key(launcher_id, shot_count, run_id))

    def write_run(self, run_id: str, launcher_id: str, shot_count: int, tables: dict[str, pa.Table],
                  files: dict[str, bytes]) -> Location:
        """Write one run's tables (every dataset of ``storage.tables.DATASETS``) and files, replacing
        any earlier version of the run, atomically. Returns where the run now is."""
        missing = set(DATASETS) - set(tables)
        if missing:
            raise StoreError(f"tables missing for run {run_id}: {sorted(missing)}")
        # lazily, one table's Parquet bytes at a time
        objects = itertools.chain(((f"{name}.parquet", parquet_bytes(t)) for name, t in tables.items()),
                                  files.items())
        return self._write_run(run_id, launcher_id, shot_count, objects)

    def _run_file(self, run_id: str, name: str) -> str:
        paths = self.run_paths(run_id)
        if not paths:
            raise StoreError(f"run {run_id!r} is not in the store", file=str(self.root))
        return f"{paths[0]}/{name}"

    def read_run_table(self, run_id: str, name: str, columns: list[str] | None = None) -> pa.Table:
        """One dataset (``deviation``, ``straightness``, ...) of a stored run."""
        with self._open(self._run_file(run_id, f"{name}.parquet")) as fh:
            return pq.ParquetFile(fh).read(columns=columns)

    def read_run_bytes(self, run_id: str, name: str) -> bytes:
        """One file (``profile.json``, ``config.json``, ``run.json``) of a stored run."""
        with self._open(self._run_file(run_id, name)) as fh:
            return fh.read()

    # ------------------------------------------------------------------ fleet datasets
    def _read_fleet(self, name: str) -> pa.Table | None:
        location = self._location(fleet_key(name))
        if not self._exists(location):
            return None
        with self._open(location) as fh:
            return conform(name, pq.ParquetFile(fh).read())  # a file of an older version: new columns null

    def write_fleet(self, tables: dict[str, pa.Table], launcher_id: str | None = None) -> None:
        """Replace ``launcher_id``'s rows (or all rows) of fleet datasets: each dataset's file is
        rewritten whole, atomically. The folder store holds its lock and then rewrites
        ``bore.duckdb``; on S3 there is no lock: one fleet refresh at a time per store (the Dagster
        fleet job is a single run)."""
        with self._writing():
            for name, table in tables.items():
                old = self._read_fleet(name) if launcher_id is not None else None
                self._put(self._location(fleet_key(name)),
                          parquet_bytes(merge_launcher_rows(name, old, launcher_id, table)))

    # ------------------------------------------------------------------ views and queries
    def _view_statements(self, con) -> list[str]:
        """The CREATE VIEW statements of every view (``con`` is where sources get registered, if any)."""
        sources = self._view_sources(con)
        out = []
        for name, schema in VIEW_SCHEMAS.items():
            cols = ", ".join(f'"{f.name}"' for f in schema)
            out.append(f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM {sources[name]}")
        out.extend(f"CREATE OR REPLACE VIEW {name} AS {sql}" for name, sql in VIEW_SQL.items())
        return out

    def _create_views(self, con) -> None:
        for stmt in self._view_statements(con):
            con.execute(stmt)

    def connect(self):
        """An in-memory DuckDB connection with the store's views (yours to use and close)."""
        con = duckdb.connect(":memory:")
        self._create_views(con)
        return con

    #: The views' text decides whether a connection can be reused for the next query: a folder
    #: store's views read globs that DuckDB expands at every query, so they stay current until a
    #: dataset gets its first file (the text changes then). An S3 store's views are datasets of the
    #: versions current when they were made: it connects afresh for every query.
    reuse_connection: bool = False

    def _views_connection(self):
        """The connection ``query`` uses: reused while the views' text is unchanged (saves ~20 ms a
        query), else new. Each query runs on its own cursor of it."""
        if not self.reuse_connection:
            return self.connect()
        stmts = tuple(self._view_statements(None))
        cached = getattr(self, "_cached_views", None)
        if cached is not None and cached[0] == stmts:
            return cached[1].cursor()
        con = duckdb.connect(":memory:")
        for stmt in stmts:
            con.execute(stmt)
        if cached is not None:
            cached[1].close()
        self._cached_views = (stmts, con)
        return con.cursor()

    def query(self, sql: str, params: Params = None) -> pa.Table:
        """Run DuckDB SQL over the views; returns an Arrow table. ``params`` are bound to the
        placeholders (``?`` or ``$1`` from a list, ``$name`` from a dict), never pasted into ``sql``:
        ``store.query("SELECT * FROM runs WHERE launcher_id = ?", [launcher_id])``."""
        if params is not None and not isinstance(params, Mapping):
            params = list(params)
        con = self._views_connection()
        try:
            rel = con.sql(sql, params=params)
            if rel is None:  # a statement without a result
                return pa.table({})
            fetch = getattr(rel, "to_arrow_table", None) or rel.arrow  # duckdb 2.x / 1.x
            return fetch()
        except duckdb.Error as exc:
            raise StoreError(f"query failed: {str(exc).splitlines()[0]}") from None
        finally:
            con.close()
