"""Read-only SQL over a store: which statements run, and the DuckDB connection they run on.

Two fences, both needed (measured on DuckDB 2.0.1):

1. :func:`read_only_statement` lets through ONE statement, and only one that reads: DuckDB's parser
   (``duckdb.extract_statements``) must call it a ``SELECT`` (which covers ``WITH``, ``VALUES``,
   ``TABLE x``, ``FROM x``, ``DESCRIBE``, ``SHOW``, ``SUMMARIZE``, ``UNPIVOT``) or an ``EXPLAIN`` /
   ``EXPLAIN ANALYZE`` of such a statement (``EXPLAIN ANALYZE`` executes what it explains: ``EXPLAIN
   ANALYZE COPY ... TO`` writes the file). Everything else (``COPY``, ``ATTACH``, ``SET``, ``PRAGMA``,
   ``CALL``, ``INSTALL``/``LOAD``, ``CREATE``, ``INSERT``, ``EXPORT``, ``PIVOT``, several statements)
   is refused with one line.
2. :func:`sandboxed_connection` gives an in-memory connection that can open only the files it is
   given: ``allowed_paths`` = exactly the snapshot's Parquet files, then ``enable_external_access =
   false`` (no other file can be read or written: ``read_text('/etc/hostname')``, ``read_csv``,
   ``glob``, ``COPY TO``, ``ATTACH`` of a file, ``INSTALL``), extension autoloading and community
   extensions off, and ``lock_configuration = true`` last (``SET enable_external_access = true``,
   ``RESET``, ``SET allowed_paths`` fail). The allowed files themselves could still be written by a
   ``COPY`` — which is why fence 1 exists; fence 2 is why a SELECT cannot read beyond the store.

DuckDB expands ``*``, ``?`` and ``[...]`` in every path it is given, even in a list of files, and
checks ``allowed_paths`` against the pattern as written as well as against the files it expands to.
:func:`duckdb_path` escapes those characters as one-character classes (``[[]``, ``[*]``, ``[?]``), which
match exactly the one file, and :func:`sandboxed_connection` allows both spellings.
"""
from __future__ import annotations

from typing import Callable, Iterable

import duckdb

from analytics.errors import StoreError

__all__ = ["READ_ONLY_KINDS", "Rows", "duckdb_path", "fetch_rows", "read_only_statement", "sandboxed_connection"]

#: What a query may be, as the refusal names it.
READ_ONLY_KINDS = "SELECT, WITH, VALUES, TABLE, FROM, DESCRIBE, SHOW, SUMMARIZE or EXPLAIN"

_GLOB = str.maketrans({"*": "[*]", "?": "[?]", "[": "[[]"})


def duckdb_path(path: str) -> str:
    """``path`` as DuckDB must be given it to open exactly that file (glob characters escaped)."""
    return str(path).translate(_GLOB)


def _first_line(exc: Exception) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


def _statements(sql: str) -> list:
    try:
        return duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise StoreError(f"query failed: {_first_line(exc)}") from None


def _explained(sql: str) -> str | None:
    """The statement an ``EXPLAIN [ANALYZE] ...`` explains (its text), found with DuckDB's tokenizer."""
    tokens = duckdb.tokenize(sql)
    i = 0
    for word in ("explain", "analyze"):
        if i < len(tokens) and tokens[i][1] == duckdb.token_type.keyword:
            end = tokens[i + 1][0] if i + 1 < len(tokens) else len(sql)
            if sql[tokens[i][0]:end].strip().lower() == word:
                i += 1
    return sql[tokens[i][0]:] if 0 < i < len(tokens) else None


def read_only_statement(sql: str) -> None:
    """Refuse (``StoreError``, one line) anything but ONE read-only statement (see the module docstring)."""
    stmts = _statements(sql)
    if len(stmts) != 1:
        raise StoreError(f"query refused: expected one statement ({READ_ONLY_KINDS}), got {len(stmts)}")
    kind = stmts[0].type
    if kind == duckdb.StatementType.EXPLAIN:
        inner = _explained(stmts[0].query)
        inner_stmts = _statements(inner) if inner else []
        if len(inner_stmts) == 1 and inner_stmts[0].type == duckdb.StatementType.SELECT:
            return
        raise StoreError(f"query refused: EXPLAIN only of a {READ_ONLY_KINDS.replace(' or EXPLAIN', '')} "
                         "statement")
    if kind != duckdb.StatementType.SELECT:
        raise StoreError(f"query refused: the store is read-only, expected {READ_ONLY_KINDS}, "
                         f"got a {kind.name} statement")


_CONFIG = {"autoload_known_extensions": False, "autoinstall_known_extensions": False,
           "allow_community_extensions": False, "allow_unsigned_extensions": False}


def sandboxed_connection(paths: Iterable[str], setup: Callable[[duckdb.DuckDBPyConnection], None]
                         ) -> duckdb.DuckDBPyConnection:
    """An in-memory connection that can open only ``paths`` (real file paths), set up by ``setup``
    (which creates the views, giving paths through :func:`duckdb_path`) and then locked."""
    con = duckdb.connect(":memory:", config=dict(_CONFIG))
    try:
        allowed = sorted({s for p in paths for s in (str(p), duckdb_path(str(p)))})
        if allowed:
            con.execute("SET allowed_paths = $paths", {"paths": allowed})
        con.execute("SET enable_external_access = false")
        setup(con)
        con.execute("SET lock_configuration = true")
    except BaseException:
        con.close()
        raise
    return con


class Rows:
    """A query's answer as rows: ``column_names`` and ``to_pylist()`` (one dict per row), the part
    of an Arrow table's interface that printing a result uses (``pipelines.cli._output``)."""

    def __init__(self, column_names: list[str], rows: list[tuple]):
        self.column_names, self._rows = list(column_names), rows

    @property
    def num_rows(self) -> int:
        return len(self._rows)

    def to_pylist(self) -> list[dict]:
        return [dict(zip(self.column_names, r)) for r in self._rows]


#: DuckDB result types whose Python values ``fetchall()`` gives exactly as pyarrow's ``to_pylist()``
#: does (a test compares them); any other column (INTERVAL, UUID, MAP, LIST, ...) is read through Arrow.
PLAIN_TYPES = frozenset({"BOOLEAN", "TINYINT", "SMALLINT", "INTEGER", "BIGINT", "UTINYINT", "USMALLINT",
                         "UINTEGER", "UBIGINT", "FLOAT", "DOUBLE", "VARCHAR", "DATE", "TIME", "TIMESTAMP",
                         "TIMESTAMP WITH TIME ZONE", "BLOB"})


def _plain(duckdb_type) -> bool:
    text = str(duckdb_type)
    return text in PLAIN_TYPES or (text.startswith("DECIMAL(") and text.endswith(")"))


def fetch_rows(rel) -> Rows:
    """The rows of DuckDB relation ``rel``: by ``fetchall()`` when every column is of a plain type
    (no pyarrow loaded), else through Arrow (the values ``to_pylist()`` gives)."""
    if all(_plain(t) for t in rel.types):
        return Rows(rel.columns, rel.fetchall())
    fetch = getattr(rel, "to_arrow_table", None) or rel.arrow  # duckdb 2.x / 1.x
    table = fetch()
    return Rows(table.column_names, list(zip(*(c.to_pylist() for c in table.columns))) if table.num_columns else [])
