"""The store: Parquet datasets on disk, DuckDB views over them.

Layout (every run in one folder, partitioned by launcher and shot count)::

    STORE/
      runs/launcher_id=L01/shot_count=600/run_id=L01-000600-a/
          runs.parquet poses.parquet deviation.parquet straightness.parquet region_summary.parquet
          config.json   (the effective configuration, its hash and the software versions)
          run.json profile.json   (copies of the run's own metadata and design profile)
      _schema/<dataset>.parquet   (empty files giving each dataset's columns)
      bore.duckdb                 (the views, for opening with DuckDB directly)
      .lock                       (one writer at a time)

A run is written into a staging folder and renamed into place; the run it replaces (same
``run_id``, in any partition) is moved aside first and deleted after, and a crash in between is
undone on the next open. So a failed ingest leaves the store as it was, and re-ingesting replaces.
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import pyarrow as pa
import pyarrow.parquet as pq

from analytics.errors import StoreError
from sensors.runformat import atomic_write_bytes, path_component

from .fleet import FLEET_SCHEMAS, fleet_view_sql, replace_launcher_rows
from .tables import DATASETS, SCHEMAS

#: Views computed in SQL over the per-run datasets. ``wear_trends`` and ``alerts`` are fleet
#: datasets (storage/fleet.py), filled by pipelines/fleet.py after each ingest.
VIEW_SQL: dict[str, str] = {}


def default_store() -> Path:
    """``$BORE_STORE`` or ``./bore-store``."""
    return Path(os.environ.get("BORE_STORE") or "bore-store")


class Store:
    """A store folder. Opening it creates it when missing and undoes any interrupted write."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).absolute()
        if self.root.exists() and not self.root.is_dir():
            raise StoreError("exists and is not a folder", file=str(self.root))
        try:
            for sub in ("runs", "_schema", ".staging", ".trash"):
                (self.root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create the store: {exc.strerror}", file=str(self.root)) from None
        all_schemas = {**SCHEMAS, **{f"fleet_{k}": v for k, v in FLEET_SCHEMAS.items()}}
        for name, schema in all_schemas.items():
            path = self.root / "_schema" / f"{name}.parquet"
            if not path.exists() or pq.read_schema(path) != schema:
                buf = pa.BufferOutputStream()
                pq.write_table(schema.empty_table(), buf)
                atomic_write_bytes(path, buf.getvalue().to_pybytes())
        with self.lock():
            self._recover()

    # ------------------------------------------------------------------ locking and recovery
    @contextmanager
    def lock(self) -> Iterator[None]:
        """Exclusive writer lock on the store (blocks until free)."""
        with open(self.root / ".lock", "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def _recover(self) -> None:
        for tmp in (self.root / ".staging").iterdir():
            shutil.rmtree(tmp, ignore_errors=True)
        for entry in (self.root / ".trash").iterdir():
            origin_file = entry / "origin.json"
            data = entry / "data"
            if origin_file.exists() and data.exists():
                origin = json.loads(origin_file.read_text())
                if not self.run_paths(origin["run_id"]):
                    Path(origin["path"]).parent.mkdir(parents=True, exist_ok=True)
                    os.replace(data, origin["path"])
            shutil.rmtree(entry, ignore_errors=True)

    # ------------------------------------------------------------------ runs
    def run_path(self, launcher_id: str, shot_count: int, run_id: str) -> Path:
        return (self.root / "runs" / f"launcher_id={path_component(launcher_id)}"
                / f"shot_count={int(shot_count)}" / f"run_id={path_component(run_id)}")

    def run_paths(self, run_id: str) -> list[Path]:
        """Folders holding ``run_id`` (one, or none; more only if something went wrong outside)."""
        return sorted(self.root.glob(f"runs/*/*/run_id={path_component(run_id)}"))

    def write_run(self, run_id: str, launcher_id: str, shot_count: int, tables: dict[str, pa.Table],
                  files: dict[str, bytes]) -> Path:
        """Write one run's tables and files, replacing any earlier version of the run, atomically."""
        missing = set(DATASETS) - set(tables)
        if missing:
            raise StoreError(f"tables missing for run {run_id}: {sorted(missing)}")
        final = self.run_path(launcher_id, shot_count, run_id)
        with self.lock():
            stage = Path(tempfile.mkdtemp(dir=self.root / ".staging"))
            try:
                for name, table in tables.items():
                    pq.write_table(table, stage / f"{name}.parquet", compression="zstd")
                for name, data in files.items():
                    (stage / name).write_bytes(data)
                moved = []
                for old in self.run_paths(run_id):
                    entry = self.root / ".trash" / uuid.uuid4().hex
                    entry.mkdir()
                    (entry / "origin.json").write_text(json.dumps({"run_id": run_id, "path": str(old)}))
                    os.replace(old, entry / "data")
                    moved.append(entry)
                final.parent.mkdir(parents=True, exist_ok=True)
                os.replace(stage, final)
            except BaseException:
                shutil.rmtree(stage, ignore_errors=True)
                self._recover()
                raise
            for entry in moved:
                shutil.rmtree(entry, ignore_errors=True)
            self._write_database()
        return final

    def delete_run(self, run_id: str) -> bool:
        """Remove a run from the store; True if it was there."""
        with self.lock():
            paths = self.run_paths(run_id)
            for p in paths:
                entry = self.root / ".trash" / uuid.uuid4().hex
                os.replace(p, entry)
                shutil.rmtree(entry, ignore_errors=True)
            self._write_database()
        return bool(paths)

    # ------------------------------------------------------------------ views
    def _view_statements(self) -> list[str]:
        out = []
        for name in DATASETS:
            files = sorted(self.root.glob(f"runs/*/*/*/{name}.parquet"))
            if files:
                src = f"read_parquet('{self.root}/runs/*/*/*/{name}.parquet', union_by_name=true)"
            else:
                src = f"read_parquet('{self.root}/_schema/{name}.parquet')"
            cols = ", ".join(f'"{f.name}"' for f in SCHEMAS[name])
            out.append(f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM {src}")
        out.extend(fleet_view_sql(self.root))
        for name, sql in VIEW_SQL.items():
            out.append(f"CREATE OR REPLACE VIEW {name} AS {sql}")
        return out

    def read_run_table(self, run_id: str, name: str, columns: list[str] | None = None) -> pa.Table:
        """One dataset (``deviation``, ``straightness``, ...) of a stored run."""
        paths = self.run_paths(run_id)
        if not paths:
            raise StoreError(f"run {run_id!r} is not in the store", file=str(self.root))
        return pq.read_table(paths[0] / f"{name}.parquet", columns=columns)

    def read_run_bytes(self, run_id: str, name: str) -> bytes:
        """One file (``profile.json``, ``config.json``, ``run.json``) of a stored run."""
        paths = self.run_paths(run_id)
        if not paths:
            raise StoreError(f"run {run_id!r} is not in the store", file=str(self.root))
        return (paths[0] / name).read_bytes()

    def write_fleet(self, tables: dict[str, pa.Table], launcher_id: str | None = None) -> None:
        """Replace ``launcher_id``'s rows (or all rows) of fleet datasets, atomically per file, and
        rewrite ``bore.duckdb``."""
        with self.lock():
            for name, table in tables.items():
                replace_launcher_rows(self.root, name, launcher_id, table)
            self._write_database()

    def connect(self):
        """An in-memory DuckDB connection with the store's views."""
        import duckdb

        con = duckdb.connect(":memory:")
        for stmt in self._view_statements():
            con.execute(stmt)
        return con

    def _write_database(self) -> None:
        """(Re)write ``bore.duckdb`` with the views, atomically."""
        import duckdb

        target = self.root / "bore.duckdb"
        fd, tmp = tempfile.mkstemp(dir=self.root / ".staging", suffix=".duckdb")
        os.close(fd)
        os.unlink(tmp)
        try:
            con = duckdb.connect(tmp)
            for stmt in self._view_statements():
                con.execute(stmt)
            con.close()
            os.replace(tmp, target)
        finally:
            for p in (tmp, tmp + ".wal"):
                if os.path.exists(p):
                    os.unlink(p)

    def query(self, sql: str) -> pa.Table:
        """Run DuckDB SQL over the views; returns an Arrow table."""
        import duckdb

        con = self.connect()
        try:
            rel = con.sql(sql)
            if rel is None:  # a statement without a result
                return pa.table({})
            fetch = getattr(rel, "to_arrow_table", None) or rel.arrow  # duckdb 2.x / 1.x
            return fetch()
        except duckdb.Error as exc:
            raise StoreError(f"query failed: {str(exc).splitlines()[0]}") from None
        finally:
            con.close()


def open_store(location: str | os.PathLike | None = None):
    """The store at ``location`` (default ``$BORE_STORE``, else ``./bore-store``): a folder, or
    ``s3://bucket/prefix`` for S3-compatible object storage (``storage.objectstore``)."""
    loc = str(location) if location is not None else (os.environ.get("BORE_STORE") or "bore-store")
    if loc.startswith("s3:/") and not loc.startswith("s3://"):  # a URL that went through pathlib.Path
        loc = "s3://" + loc[len("s3:/"):]
    if loc.startswith("s3://"):
        from .objectstore import ObjectStore

        return ObjectStore(loc)
    return Store(loc)
