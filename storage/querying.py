"""The read side every store shares: the views over one committed state, the sandboxed connections
they live on, and ``query`` (a mixin of :class:`storage.base.BoreStore`).

Values reach SQL as bound parameters (``query(sql, params)``). The only literal built by hand is a
file path in the views' DDL, through :func:`sql_string` (and ``storage.sandbox.duckdb_path``).
"""
from __future__ import annotations

import threading
from typing import Any, Mapping, Sequence, Union

import duckdb
import pyarrow as pa

from analytics.errors import StoreError

from .fleet import FLEET_SCHEMAS, FLEET_VIEW_SQL
from .sandbox import read_only_statement, sandboxed_connection
from .tables import SCHEMAS

__all__ = ["Params", "Querying", "VIEW_SCHEMAS", "VIEW_SQL", "sql_string"]

#: Views computed in SQL over the datasets, created after them (name -> SELECT). ``wear_trends`` and
#: ``alerts`` are fleet datasets (storage/fleet.py), filled by pipelines/fleet.py after each ingest.
VIEW_SQL: dict[str, str] = dict(FLEET_VIEW_SQL)  # fleet_status (storage/fleet.py)

#: One view per stored dataset, with exactly these columns: the per-run datasets, then the fleet ones.
VIEW_SCHEMAS: dict[str, pa.Schema] = {**SCHEMAS, **FLEET_SCHEMAS}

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
        sources = sources if sources is not None else self._view_sources(con, state)
        out = []
        for name, schema in VIEW_SCHEMAS.items():
            cols = ", ".join(f'"{f.name}"' for f in schema)
            out.append(f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM {sources[name]}")
        out.extend(f"CREATE OR REPLACE VIEW {name} AS {sql}" for name, sql in VIEW_SQL.items())
        return out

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

    def query(self, sql: str, params: Params = None) -> pa.Table:
        """Run ONE read-only DuckDB statement (``storage.sandbox.READ_ONLY_KINDS``) over the views of
        the last committed state (of the snapshot inside ``snapshot()``); returns an Arrow table.
        Anything else is refused with a one-line ``StoreError``. ``params`` are bound to the
        placeholders (``?`` or ``$1`` from a list, ``$name`` from a dict), never pasted into ``sql``:
        ``store.query("SELECT * FROM runs WHERE launcher_id = ?", [launcher_id])``."""
        read_only_statement(sql)
        if params is not None and not isinstance(params, Mapping):
            params = list(params)
        con = self._views_connection(self._read_state())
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
