"""``STORE/bore.duckdb``: the folder store's views for users who open DuckDB directly
(``duckdb bore-store/bore.duckdb``), kept in step with the manifest (storage/manifest.py).

Rewriting a DuckDB file costs 0.2-0.6 s on this machine, too much for every commit, so its views do
not name the current files: each reads a glob over the version folders (``runs/*/*/*/v=*/<dataset>
.parquet``, ``fleet/*/v=*/<dataset>.parquet``; ``hive_partitioning = false``: the ids come from the data)
and keeps the rows of the files listed in ``STORE/_current.parquet`` (one column ``file``: the current
version's files of every run and fleet dataset), which every commit rewrites atomically (a few ms).
Run folders and fleet files of the old layout that are still current are listed by name. The
database is rewritten only when the views' text changes (a dataset gets its first file, an old-layout
folder is replaced); ``bore.duckdb.views`` holds that text's hash and the commit ``_current.parquet``
shows, so the next writer finishes the job when a writer died between the commit and these files.

A user's query sees the state of the last ``_current.parquet`` written, whole; a version deleted after
its grace period while a query of ``bore.duckdb`` is being planned can make that query fail once (the
store's own queries, ``Store.query``, never read a version their manifest does not name).
"""
from __future__ import annotations

import hashlib
import os
import tempfile

import duckdb
import pyarrow as pa

from .base import parquet_bytes, sql_string
from .files import atomic_write_bytes
from .fleet import FLEET_SCHEMAS
from .sandbox import duckdb_path
from .tables import DATASETS

__all__ = ["CURRENT", "STAMP", "refresh", "up_to_date"]

CURRENT = "_current.parquet"
STAMP = "bore.duckdb.views"


def _current_files(root, man) -> list[str]:
    files = [f"{root}/{r['path']}/{name}" for r in man.runs.values() for name in r["files"]
             if name.endswith(".parquet")]
    return sorted(files + [f"{root}/{p}" for e in man.fleet.values() for p in e["files"].values()
                           if p.endswith(".parquet")])


def _sources(store, man) -> dict[str, str]:
    root, esc = store.root, duckdb_path(str(store.root))  # a glob over the root: its own characters escaped
    keep = f"filename IN (SELECT file FROM read_parquet({sql_string(duckdb_path(f'{root}/{CURRENT}'))}))"
    paths: dict[str, list[str]] = {}
    for name in DATASETS:
        runs = [r for r in man.runs.values() if f"{name}.parquet" in r["files"]]
        globs = [f"{esc}/runs/*/*/*/v=*/{name}.parquet"] if any("/v=" in r["path"] for r in runs) else []
        paths[name] = globs + sorted(duckdb_path(f"{root}/{r['path']}/{name}.parquet")
                                     for r in runs if "/v=" not in r["path"])
    for name in FLEET_SCHEMAS:
        ps = [e["files"][name] for e in man.fleet.values() if name in e["files"]]
        paths[name] = ([f"{esc}/fleet/*/v=*/{name}.parquet"] if any("/v=" in p for p in ps) else []) + \
            sorted(duckdb_path(f"{root}/{p}") for p in ps if "/v=" not in p)
    out = {}
    for name, ps in paths.items():
        if not ps:
            out[name] = f"read_parquet({sql_string(duckdb_path(str(store._schema_file(name))))})"
            continue
        listed = ", ".join(sql_string(p) for p in ps)
        out[name] = (f"(SELECT * FROM read_parquet([{listed}], hive_partitioning = false, union_by_name = true, "
                     f"filename = true) WHERE {keep})")
    return out


def _stamp(root) -> tuple[str, str]:
    try:
        digest, commit = (root / STAMP).read_text().split()
        return digest, commit
    except (OSError, ValueError):
        return "", ""


def up_to_date(root, man) -> bool:
    """Whether ``bore.duckdb`` and ``_current.parquet`` show the commit of ``man``."""
    return (root / "bore.duckdb").exists() and _stamp(root)[1] == man.commit


def refresh(store, man) -> None:
    """Write ``_current.parquet`` for ``man``, and ``bore.duckdb`` when its views' text changed."""
    root = store.root
    files = pa.table({"file": pa.array(_current_files(root, man), pa.string())})
    atomic_write_bytes(root / CURRENT, parquet_bytes(files), fsync=False)  # derived: rebuilt by the next writer
    sources = _sources(store, man)
    stmts = store._view_statements(None, None, sources)
    digest = hashlib.sha256("\n".join(stmts).encode()).hexdigest()
    target = root / "bore.duckdb"
    if not target.exists() or _stamp(root)[0] != digest:
        fd, tmp = tempfile.mkstemp(dir=root / ".staging", suffix=".duckdb")
        os.close(fd)
        os.unlink(tmp)
        try:
            con = duckdb.connect(tmp)
            for stmt in stmts:
                con.execute(stmt)
            con.close()
            os.replace(tmp, target)
        finally:
            for p in (tmp, tmp + ".wal"):
                if os.path.exists(p):
                    os.unlink(p)
    atomic_write_bytes(root / STAMP, f"{digest} {man.commit}\n".encode(), fsync=False)
