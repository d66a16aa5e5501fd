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

**Copied or moved, and read by every DuckDB we allow.** The views name no absolute path: each finds the
store from the path of the database file DuckDB opened, which DuckDB gives (in every version from 1.0) as
the default ``temp_directory``, ``<database>.tmp`` (:data:`ROOT_SQL`; glob characters of the folder's
name escaped at query time). So ``cp -a store elsewhere`` (or ``mv``) then ``duckdb elsewhere/bore.duckdb``
reads the copy's files, from any working directory. A relative path in a view would be resolved against
the process's working directory, not the database's folder (DuckDB 1.0 and 2.0, measured): it would read
whichever store the user stands in. Opened any other way (``ATTACH``ed to another session, or with
``temp_directory`` set), the views refuse in one line rather than guess. ``_current.parquet`` lists each
current file by its key, the end of its path from ``run_id=`` or ``fleet/`` on (:func:`file_key`), so the
listing holds for any copy. The database is written in storage format ``v1.0.0``
(``storage_compatibility_version``), which every DuckDB allowed by ``pyproject.toml`` (1.0 to 2.x) reads;
DuckDB 2 writes ``v2.0.0`` by default, which DuckDB 1.x refuses ("version number 69").
"""
from __future__ import annotations

import hashlib
import os
import re
import tempfile

import duckdb
import pyarrow as pa

from .base import parquet_bytes, sql_string
from .files import atomic_write_bytes
from .sandbox import duckdb_path
from .views import DATASETS, FLEET_DATASETS

__all__ = ["CURRENT", "STAMP", "ROOT_SQL", "file_key", "refresh", "up_to_date"]

CURRENT = "_current.parquet"
STAMP = "bore.duckdb.views"
NAME = "bore.duckdb"
#: The storage format bore.duckdb is written in: the oldest DuckDB allowed (1.0) reads it.
STORAGE_VERSION = "v1.0.0"

_WRONG_OPEN = (f"{NAME} finds the store's files from its own path, which DuckDB gives as temp_directory "
               f"(default: the database file + .tmp): open the file itself (duckdb STORE/{NAME}), not ATTACHed, "
               "and leave temp_directory at its default")
#: The store's folder, as DuckDB names the database file it opened, with a trailing ``/`` (or ``''``:
#: the working directory); an error when DuckDB did not open ``bore.duckdb`` itself.
ROOT_SQL = (f"(CASE WHEN ends_with(current_setting('temp_directory'), {sql_string(NAME + '.tmp')}) "
            f"THEN regexp_replace(current_setting('temp_directory'), '[^/]*$', '') "
            f"ELSE error({sql_string(_WRONG_OPEN)}) END)")
#: The same, glob characters escaped as storage.sandbox.duckdb_path does (``*`` -> ``[*]``).
_GLOB_SQL = f"regexp_replace({ROOT_SQL}, '([*?\\[])', '[\\1]', 'g')"
#: A current file's key: its path from ``run_id=`` (runs) or ``fleet/`` (fleet datasets: ``fleet/<launcher>/v=<version>/``,
#: or an older layout's ``fleet/<dataset>/`` or ``fleet/``) on.
_KEYS = {"run": r"run_id=[^/]*/(v=[^/]*/)?[^/]*$", "fleet": r"fleet/([^/]*/){0,2}[^/]*$"}


def file_key(rel: str) -> str:
    """The key ``_current.parquet`` lists a file by (a run's or fleet dataset's path relative to the
    store): what the views' ``regexp_extract(filename, ...)`` gives for it, from any copy of the store."""
    for kind in ("run", "fleet"):
        m = re.search(_KEYS[kind], rel) if rel.startswith("runs/" if kind == "run" else "fleet/") else None
        if m:
            return m.group(0)
    raise ValueError(f"not a run or fleet file of the store: {rel!r}")


def _at_root(rel: str) -> str:
    """``rel`` (relative to the store, its characters escaped for a glob or not) at the store's root."""
    return f"({_GLOB_SQL} || {sql_string(rel)})"


def _current_files(man) -> list[str]:
    files = [f"{r['path']}/{name}" for r in man.runs.values() for name in r["files"] if name.endswith(".parquet")]
    fleet = [p for e in man.fleet.values() for p in e["files"].values() if p.endswith(".parquet")]
    return sorted(file_key(f) for f in files + fleet)


def _sources(store, man) -> dict[str, str]:
    current = f"(SELECT file FROM read_parquet({_at_root(CURRENT)}))"
    paths: dict[str, list[str]] = {}
    for name in DATASETS:
        runs = [r for r in man.runs.values() if f"{name}.parquet" in r["files"]]
        globs = [_at_root(f"runs/*/*/*/v=*/{name}.parquet")] if any("/v=" in r["path"] for r in runs) else []
        paths[name] = globs + sorted(_at_root(duckdb_path(f"{r['path']}/{name}.parquet"))
                                     for r in runs if "/v=" not in r["path"])
    for name in FLEET_DATASETS:
        ps = [e["files"][name] for e in man.fleet.values() if name in e["files"]]
        paths[name] = ([_at_root(f"fleet/*/v=*/{name}.parquet")] if any("/v=" in p for p in ps) else []) + \
            sorted(_at_root(duckdb_path(p)) for p in ps if "/v=" not in p)
    out = {}
    for name, ps in paths.items():
        if not ps:
            schema = store._schema_file(name).relative_to(store.root).as_posix()
            out[name] = f"read_parquet({_at_root(duckdb_path(schema))})"
            continue
        key = _KEYS["run" if name in DATASETS else "fleet"]
        out[name] = (f"(SELECT * FROM read_parquet([{', '.join(ps)}], hive_partitioning = false, "
                     f"union_by_name = true, filename = true) "
                     f"WHERE regexp_extract(filename, {sql_string(key)}) IN {current})")
    return out


def _config(root) -> dict:
    """The writer's settings: the views bind against the store (temp_directory as when a user opens
    ``STORE/bore.duckdb``), and the file is written in :data:`STORAGE_VERSION` (DuckDB 1.0 knows no
    such setting: it writes that format anyway)."""
    cfg = {"temp_directory": str(root / f"{NAME}.tmp")}
    if tuple(int(x) for x in re.findall(r"\d+", duckdb.__version__)[:2]) >= (1, 1):
        cfg["storage_compatibility_version"] = STORAGE_VERSION
    return cfg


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
    files = pa.table({"file": pa.array(_current_files(man), pa.string())})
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
            con = duckdb.connect(tmp, config=_config(root))
            for stmt in stmts:
                con.execute(stmt)
            con.close()
            os.replace(tmp, target)
        finally:
            for p in (tmp, tmp + ".wal"):
                if os.path.exists(p):
                    os.unlink(p)
    atomic_write_bytes(root / STAMP, f"{digest} {man.commit}\n".encode(), fsync=False)
