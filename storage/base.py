"""The store interface (:class:`BoreStore`) and everything the stores have in common.

Two stores implement it: the folder store (``storage.store.Store``) and the S3 object store
(``storage.objectstore.ObjectStore``). What they share lives here once: the run layout relative to
the store's root, the required-tables check, serialising tables to Parquet, reading a run's files,
the fleet-table merge, the views (their columns and SQL: ``storage.views``), snapshots, the
cross-launcher guard and running a read-only query. A store overrides only what differs: where a key is
(:meth:`BoreStore._location`), how an object is written and opened, what its last committed state is
(:meth:`BoreStore._state`: which version of which run is current), how a run is made current or
deleted, and what each view reads from (:meth:`BoreStore._view_sources`).

**Identities.** Partition folders name ids by ``storage.ids.encode_id`` (reversible, injective); the
views read ``run_id``, ``launcher_id`` and ``shot_count`` from the data files (``hive_partitioning =
false``), never from folder names. A run_id is one run in the whole store: writing it under another
launcher than the one it is stored under is refused (``write_run(..., allow_move=True)`` moves it).

**Reading.** Every read works on one :class:`StoreState` (the set of current run versions), taken
without any lock: each query (or, inside ``with store.snapshot():``, every query and
``read_run_table`` of that block) sees one committed state whole. ``query`` runs ONE read-only
statement on a sandboxed connection (``storage.sandbox``).

Values reach SQL as bound parameters (``query(sql, params)``). The only literal built by hand is a
file path in the views' DDL, through :func:`sql_string` (and ``storage.sandbox.duckdb_path``).
"""
from __future__ import annotations

import abc
import itertools
import threading
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, ContextManager, Iterable, Iterator, Mapping, Sequence, Union

from typing import TYPE_CHECKING

import duckdb

from analytics.errors import StoreError

from .ids import encode_id
from .sandbox import Rows, fetch_rows, read_only_statement, sandboxed_connection
from .views import DATASETS, VIEW_SQL, view_statements

if TYPE_CHECKING:  # pyarrow is loaded by what writes or returns Arrow, never to read a query's rows
    import pyarrow as pa

__all__ = ["BoreStore", "RunEntry", "Rows", "check_move", "check_tables", "StoreState", "VIEW_SCHEMAS", "VIEW_SQL",
           "Location", "fleet_key", "parquet_bytes", "run_key", "sql_string"]


def __getattr__(name: str):
    if name == "VIEW_SCHEMAS":  # every view's Arrow schema (storage.views.VIEW_COLUMNS), built when asked for
        from .views import VIEW_COLUMNS, arrow_schema

        return {view: arrow_schema(cols) for view, cols in VIEW_COLUMNS.items()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

#: Where an object is: a ``Path`` in the folder store, a ``bucket/key`` string on S3.
Location = Union[Path, str]

@dataclass(frozen=True)
class RunEntry:
    """One stored run as a state lists it: its keys and where its current version is. ``files``: the
    objects of that version (None: every dataset of ``storage.tables.DATASETS`` and the run's files)."""
    launcher_id: str
    shot_count: int
    location: Location
    files: tuple[str, ...] | None = None

    def has(self, name: str) -> bool:
        return self.files is None or name in self.files


@dataclass(frozen=True)
class StoreState:
    """A committed state of a store: the current version of every run. ``token`` identifies it (two
    states with equal tokens are the same); ``fleet``: where each fleet dataset is (None: not yet
    written); ``cache``: what a store keeps with the state (the S3 store: the fleet tables read)."""
    token: Any
    runs: Mapping[str, RunEntry]
    fleet: Mapping[str, Any]
    cache: dict = field(default_factory=dict, compare=False)


#: Query parameters: a list for ``?`` / ``$1`` placeholders, a dict for ``$name``.
Params = Union[Sequence[Any], Mapping[str, Any], None]


def sql_string(value: Any) -> str:
    """``str(value)`` as a SQL string literal: in single quotes, each single quote doubled.

    The ONE place in ``storage/`` that writes a value into SQL text. It exists for the views' DDL
    (``CREATE VIEW ... FROM read_parquet('<path>')``), which cannot take bound parameters; every
    other value goes to DuckDB or SQLAlchemy as a bound parameter. Glob characters (``*?[``) in a
    path are not escaped here (``storage.sandbox.duckdb_path`` does that)."""
    return "'" + str(value).replace("'", "''") + "'"


def run_key(launcher_id: str, shot_count: int, run_id: str) -> str:
    """A run's folder relative to the store's root: partitioned by launcher and shot count, each id
    encoded by ``storage.ids.encode_id``. Each version of the run is a folder ``v=<version>/`` below it."""
    return (f"runs/launcher_id={encode_id(launcher_id)}/shot_count={int(shot_count)}"
            f"/run_id={encode_id(run_id)}")


def fleet_key(name: str) -> str:
    """A fleet dataset's file relative to the store's root."""
    return f"fleet/{name}.parquet"


def parquet_bytes(table: pa.Table) -> bytes:
    """``table`` as a zstd-compressed Parquet file. Only the string columns (ids, regions, status) are
    dictionary-encoded: Parquet's default tries a dictionary for every column and falls back for the
    measurements, which costs time and space (a run's deviation: 0.037 -> 0.020 s, 1.23 -> 0.89 MB)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    buf = pa.BufferOutputStream()
    strings = [f.name for f in table.schema if pa.types.is_string(f.type) or pa.types.is_large_string(f.type)]
    pq.write_table(table, buf, compression="zstd", use_dictionary=strings)
    return buf.getvalue().to_pybytes()


def check_move(stored: str | None, run_id: str, launcher_id: str, allow_move: bool) -> None:
    """Refuse (``StoreError`` naming both launchers) to store ``run_id`` under ``launcher_id`` when it
    is ``stored`` under another launcher, unless ``allow_move``."""
    if stored is not None and stored != launcher_id and not allow_move:
        raise StoreError(f"run {run_id!r} is stored under launcher {stored!r}; refusing to store it under "
                         f"launcher {launcher_id!r} (a run_id is one run in the whole store; move it on purpose "
                         "with allow_move)")


def check_tables(run_id: str, launcher_id: str, shot_count: int, tables: Mapping[str, pa.Table]) -> None:
    """Refuse a run's tables unless every dataset is there and its key columns hold exactly the run's
    ids (the views read the ids from the data: they must be the ones the run is stored under)."""
    import pyarrow.compute as pc

    missing = set(DATASETS) - set(tables)
    if missing:
        raise StoreError(f"tables missing for run {run_id}: {sorted(missing)}")
    for name, table in tables.items():
        for col, want in (("run_id", run_id), ("launcher_id", launcher_id), ("shot_count", int(shot_count))):
            if col in table.column_names and table.num_rows:
                got = pc.unique(table.column(col)).to_pylist()
                if got != [want]:
                    raise StoreError(f"run {run_id!r}: table {name} has {col} {got[:3]!r}, expected {want!r}")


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
    def _state(self) -> StoreState:
        """The last committed state, read without any lock."""

    @abc.abstractmethod
    def _write_run(self, run_id: str, launcher_id: str, shot_count: int,
                   objects: Iterable[tuple[str, bytes]], allow_move: bool) -> Location:
        """Make ``objects`` (file name, content) the current version of the run, atomically, after
        :func:`check_move` against the state it replaces, and return its location."""

    @abc.abstractmethod
    def delete_run(self, run_id: str) -> bool:
        """Remove a run from the store; True if it was there."""

    @abc.abstractmethod
    def vacuum(self) -> int:
        """Remove what interrupted writes left behind; returns how many leftovers were removed."""

    @abc.abstractmethod
    def _view_sources(self, con, state: StoreState) -> dict[str, str]:
        """For every view of ``storage.views.VIEW_COLUMNS``, the SQL it selects from on DuckDB connection
        ``con`` for ``state`` (a ``read_parquet(...)`` call, or a relation registered on ``con``)."""

    def _view_files(self, state: StoreState) -> list[str]:
        """The local files the views of ``state`` read (the only files a query may open)."""
        return []

    def _writing(self) -> ContextManager[None]:
        """Held around every write (the folder store's lock); none by default."""
        return nullcontext()

    # ------------------------------------------------------------------ states and snapshots
    def _pins(self) -> threading.local:
        pins = self.__dict__.get("_pin_local")
        if pins is None:
            pins = self.__dict__.setdefault("_pin_local", threading.local())
        return pins

    def _read_state(self) -> StoreState:
        """The state reads use: the snapshot's inside ``with self.snapshot():``, else the latest."""
        pinned = getattr(self._pins(), "state", None)
        return pinned if pinned is not None else self._state()

    @contextmanager
    def snapshot(self) -> Iterator[StoreState]:
        """Inside the block, every ``query``, ``read_run_table``, ``read_run_bytes`` and ``run_paths``
        of this store object (in this thread) reads the state committed when the block was entered,
        whatever is written meanwhile. Nested blocks keep the outer snapshot. Writes are not affected:
        they always start from the latest committed state. A snapshot is good for the store's grace
        period (the folder store keeps replaced versions ``Store.grace_s`` seconds)."""
        pins = self._pins()
        if getattr(pins, "state", None) is not None:
            yield pins.state
            return
        pins.state = self._state()
        try:
            yield pins.state
        finally:
            pins.state = None

    # ------------------------------------------------------------------ runs
    def run_path(self, launcher_id: str, shot_count: int, run_id: str) -> Location:
        """The folder below which a run with these keys is put (each version in its own subfolder)."""
        return self._location(run_key(launcher_id, shot_count, run_id))

    def run_paths(self, run_id: str) -> list:
        """Where the current version of ``run_id`` is: one location, or none."""
        entry = self._read_state().runs.get(run_id)
        return [entry.location] if entry else []

    def stored_launcher(self, run_id: str) -> str | None:
        """The launcher ``run_id`` is stored under in the last committed state, or None (cheap: no
        query, the state's run list)."""
        entry = self._state().runs.get(run_id)
        return entry.launcher_id if entry else None


    def write_run(self, run_id: str, launcher_id: str, shot_count: int, tables: dict[str, pa.Table],
                  files: dict[str, bytes], allow_move: bool = False) -> Location:
        """Write one run's tables (every dataset of ``storage.tables.DATASETS``) and files, replacing
        any earlier version of the run, atomically. Returns where the run now is. A run_id stored under
        another launcher is refused (``StoreError`` naming both) unless ``allow_move``."""
        check_tables(run_id, launcher_id, shot_count, tables)
        # lazily, one table's Parquet bytes at a time
        objects = itertools.chain(((f"{name}.parquet", parquet_bytes(t)) for name, t in tables.items()),
                                  files.items())
        return self._write_run(run_id, launcher_id, shot_count, objects, allow_move)

    def write_runs(self, runs: Iterable[tuple[str, str, int, dict[str, pa.Table], dict[str, bytes]]],
                   allow_move: bool = False) -> list[Location]:
        """``write_run`` for each ``(run_id, launcher_id, shot_count, tables, files)``; the folder store
        commits them at once (for bulk loads such as ``bore bench fleet``)."""
        return [self.write_run(*run, allow_move=allow_move) for run in runs]

    def _run_file(self, run_id: str, name: str) -> str:
        paths = self.run_paths(run_id)
        if not paths:
            raise StoreError(f"run {run_id!r} is not in the store", file=str(self.root))
        return f"{paths[0]}/{name}"

    def read_run_table(self, run_id: str, name: str, columns: list[str] | None = None) -> pa.Table:
        """One dataset (``deviation``, ``straightness``, ...) of a stored run."""
        import pyarrow.parquet as pq

        with self._open(self._run_file(run_id, f"{name}.parquet")) as fh:
            return pq.ParquetFile(fh).read(columns=columns)

    def read_run_bytes(self, run_id: str, name: str) -> bytes:
        """One file (``profile.json``, ``config.json``, ``run.json``) of a stored run."""
        with self._open(self._run_file(run_id, name)) as fh:
            return fh.read()

    # ------------------------------------------------------------------ fleet datasets
    def _read_fleet(self, name: str, state: StoreState | None = None) -> pa.Table | None:
        """Fleet dataset ``name`` as ``state`` (default: the latest) has it, or None if never written."""
        import pyarrow.parquet as pq

        from .fleet import conform

        location = (state or self._state()).fleet.get(name)
        if location is None or not self._exists(location):
            return None
        with self._open(location) as fh:
            return conform(name, pq.ParquetFile(fh).read())

    def _merged_fleet(self, tables: dict[str, pa.Table], launcher_id: str | None,
                      state: StoreState) -> Iterator[tuple[str, bytes]]:
        """Each dataset of ``tables`` with ``launcher_id``'s rows (or all rows) replaced, as Parquet."""
        from .fleet import merge_launcher_rows

        for name, table in tables.items():
            old = self._read_fleet(name, state) if launcher_id is not None else None
            yield name, parquet_bytes(merge_launcher_rows(name, old, launcher_id, table))

    def write_fleet(self, tables: dict[str, pa.Table], launcher_id: str | None = None) -> None:
        """Replace ``launcher_id``'s rows (or all rows) of fleet datasets, each dataset rewritten whole
        from the latest committed state (never a snapshot). The folder store commits them at once
        under its lock; on S3 there is no lock: one fleet refresh at a time per store (the Dagster
        fleet job is a single run)."""
        with self._writing():
            for name, data in self._merged_fleet(tables, launcher_id, self._state()):
                self._put(self._location(fleet_key(name)), data)

    # ------------------------------------------------------------------ views and queries
    def _view_statements(self, con, state: StoreState | None, sources: dict[str, str] | None = None) -> list[str]:
        """The CREATE VIEW statements of every view over ``sources`` (default: :meth:`_view_sources` of
        ``state``; ``con`` is where sources get registered, if any)."""
        return view_statements(sources if sources is not None else self._view_sources(con, state))

    def _sandbox(self, state: StoreState):
        """A new sandboxed connection (``storage.sandbox``) with the views of ``state``."""
        def setup(con):
            for stmt in self._view_statements(con, state):
                con.execute(stmt)
        return sandboxed_connection(self._view_files(state), setup)

    def connect(self):
        """An in-memory DuckDB connection with the store's views (of the snapshot inside
        ``snapshot()``), sandboxed like ``query``'s: it can read the views' files and nothing else,
        write no file and change no setting (yours to use and close)."""
        return self._sandbox(self._read_state())

    #: Whether ``query`` may reuse a connection for the next query of the same state: the folder
    #: store's views read files by path, valid as long as the state is (a cursor per query of a
    #: cached connection, ~20 ms saved). The S3 store registers Arrow datasets on its connection,
    #: which cursors do not see: it connects afresh for every query.
    reuse_connection: bool = False

    def _views_connection(self, state: StoreState):
        """The connection ``query`` uses for ``state``: a cursor of a cached connection while the state
        is the same (the two latest states are kept, for a snapshot beside the latest), else new."""
        if not self.reuse_connection:
            return self._sandbox(state)
        lock = self.__dict__.setdefault("_cache_lock", threading.Lock())
        with lock:
            cache: dict = self.__dict__.setdefault("_connections", {})
            con = cache.get(state.token)
        if con is None:
            con = self._sandbox(state)
            with lock:
                cache[state.token] = con
                while len(cache) > 2:  # dropped, not closed: a query of another thread may be on a cursor
                    cache.pop(next(iter(cache)))
        return con.cursor()

    def query(self, sql: str, params: Params = None) -> "pa.Table":
        """Run ONE read-only DuckDB statement (``storage.sandbox.READ_ONLY_KINDS``) over the views of
        the last committed state (of the snapshot inside ``snapshot()``); returns an Arrow table.
        Anything else is refused with a one-line ``StoreError``. ``params`` are bound to the
        placeholders (``?`` or ``$1`` from a list, ``$name`` from a dict), never pasted into ``sql``:
        ``store.query("SELECT * FROM runs WHERE launcher_id = ?", [launcher_id])``."""
        return self._run(sql, params, arrow=True)

    def rows(self, sql: str, params: Params = None) -> Rows:
        """``query``'s answer as :class:`storage.sandbox.Rows` (``column_names``, ``to_pylist()``: the
        same values as the Arrow table's), read without loading pyarrow when every column is of a
        plain type (``bore query``, the staleness check)."""
        return self._run(sql, params, arrow=False)

    def _run(self, sql: str, params: Params, arrow: bool):
        read_only_statement(sql)
        if params is not None and not isinstance(params, Mapping):
            params = list(params)
        con = self._views_connection(self._read_state())
        try:
            rel = con.sql(sql, params=params)
            if rel is None:  # a statement without a result
                import pyarrow as pa

                return pa.table({}) if arrow else Rows([], [])
            if not arrow:
                return fetch_rows(rel)
            fetch = getattr(rel, "to_arrow_table", None) or rel.arrow  # duckdb 2.x / 1.x
            return fetch()
        except duckdb.Error as exc:
            raise StoreError(f"query failed: {str(exc).splitlines()[0]}") from None
        finally:
            con.close()
