"""The read side every store shares: the views over one committed state, the sandboxed connections
they live on, and ``query`` (a mixin of :class:`storage.base.BoreStore`).

Values reach SQL as bound parameters (``query(sql, params)``). The only literal built by hand is a
file path in the views' DDL, through :func:`sql_string` (and ``storage.sandbox.duckdb_path``).
"""
from __future__ import annotations

import threading
from typing import TYPE_CHECKING, Any, Mapping, Sequence, Union

import duckdb

from analytics.errors import StoreError

from .sandbox import Rows, fetch_rows, read_only_statement, sandboxed_connection
from .views import VIEW_SQL, view_statements

if TYPE_CHECKING:  # pyarrow is loaded by what returns Arrow, never to read a query's rows (``rows``)
    import pyarrow as pa

__all__ = ["Params", "Querying", "Rows", "VIEW_SCHEMAS", "VIEW_SQL", "sql_string"]


def __getattr__(name: str):
    if name == "VIEW_SCHEMAS":  # every view's Arrow schema (storage.views.VIEW_COLUMNS), built when asked for
        from .views import VIEW_COLUMNS, arrow_schema

        return {view: arrow_schema(cols) for view, cols in VIEW_COLUMNS.items()}
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

#: Query parameters: a list for ``?`` / ``$1`` placeholders, a dict for ``$name``.
Params = Union[Sequence[Any], Mapping[str, Any], None]


def sql_string(value: Any) -> str:
    """``str(value)`` as a SQL string literal: in single quotes, each single quote doubled.

    The ONE place in ``storage/`` that writes a value into SQL text. It exists for the views' DDL
    (``CREATE VIEW ... FROM read_parquet('<path>')``), which cannot take bound parameters; every
    other value goes to DuckDB or SQLAlchemy as a bound parameter. Glob characters (``*?[``) in a
    path are not escaped here (``storage.sandbox.duckdb_path`` does that)."""
    return "'" + str(value).replace("'", "''") + "'"


class Querying:
    """What ``BoreStore`` reads with: a store provides ``_read_state()``, ``_view_sources(con, state)``
    and ``_view_files(state)``."""

    # ------------------------------------------------------------------ views and queries
    def _view_statements(self, con, state, sources: dict[str, str] | None = None) -> list[str]:
        """The CREATE VIEW statements of every view over ``sources`` (default: :meth:`_view_sources` of
        ``state``; ``con`` is where sources get registered, if any)."""
        return view_statements(sources if sources is not None else self._view_sources(con, state))

    def _sandbox(self, state):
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

    def _views_connection(self, state):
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
