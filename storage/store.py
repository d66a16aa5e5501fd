"""The folder store: Parquet datasets on disk, DuckDB views over them (a :class:`storage.base.BoreStore`).

Layout (every run in one folder, partitioned by launcher and shot count, ``storage.base.run_key``)::

    STORE/
      runs/launcher_id=L01/shot_count=600/run_id=L01-000600-a/
          runs.parquet poses.parquet deviation.parquet straightness.parquet region_summary.parquet
          config.json   (the effective configuration, its hash and the software versions)
          run.json profile.json   (copies of the run's own metadata and design profile)
      fleet/<dataset>.parquet     (storage/fleet.py)
      _schema/<dataset>.parquet   (empty files giving each dataset's columns)
      bore.duckdb                 (the views, for opening with DuckDB directly)
      .lock                       (one writer at a time)

A run is written into a staging folder and renamed into place; the run it replaces (same
``run_id``, in any partition) is moved aside first and deleted after, and a crash in between is
undone on the next open. So a failed ingest leaves the store as it was, and re-ingesting replaces.
Every write holds the lock and ends by rewriting ``bore.duckdb``.
"""
from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from analytics.errors import StoreError

from .base import VIEW_SCHEMAS, VIEW_SQL, BoreStore, fleet_key, parquet_bytes, sql_string
from .files import atomic_write_bytes, path_component
from .fleet import FLEET_SCHEMAS
from .tables import DATASETS

__all__ = ["Store", "VIEW_SQL"]

# globs over the layout of storage.base.run_key: one run's folder (any partition), one dataset's files
_RUN_GLOB = "runs/*/*/run_id={run_id}"
_DATASET_GLOB = "runs/*/*/*/{name}.parquet"


class Store(BoreStore):
    """A store folder. Opening it creates it when missing and undoes any interrupted write."""

    reuse_connection = True  # the views read globs (see BoreStore.reuse_connection)

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).absolute()
        if self.root.exists() and not self.root.is_dir():
            raise StoreError("exists and is not a folder", file=str(self.root))
        try:
            for sub in ("runs", "_schema", ".staging", ".trash"):
                (self.root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create the store: {exc.strerror}", file=str(self.root)) from None
        for name, schema in VIEW_SCHEMAS.items():
            path = self._schema_file(name)
            if not path.exists() or pq.read_schema(path) != schema:
                atomic_write_bytes(path, parquet_bytes(schema.empty_table()))
        with self.lock():
            self._recover()

    def _schema_file(self, name: str) -> Path:
        """The empty Parquet file giving dataset ``name``'s columns (fleet datasets: ``fleet_<name>``)."""
        return self.root / "_schema" / f"{'fleet_' if name in FLEET_SCHEMAS else ''}{name}.parquet"

    # ------------------------------------------------------------------ objects
    def _location(self, key: str) -> Path:
        return self.root / key

    def _exists(self, location) -> bool:
        return Path(location).exists()

    def _open(self, location):
        return pa.OSFile(str(location), "rb")

    def _put(self, location, data: bytes) -> None:
        atomic_write_bytes(Path(location), data)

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

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """The lock around a write, and ``bore.duckdb`` rewritten after it succeeded."""
        with self.lock():
            yield
            self._write_database()

    def _recover(self) -> int:
        """Undo interrupted writes (caller holds the lock); returns the number of leftovers removed."""
        n = 0
        for tmp in (self.root / ".staging").iterdir():  # a run's staging folder, or a bore.duckdb being written
            if tmp.is_dir():
                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink(missing_ok=True)
            n += 1
        for entry in (self.root / ".trash").iterdir():
            origin_file = entry / "origin.json"
            data = entry / "data"
            if origin_file.exists() and data.exists():
                origin = json.loads(origin_file.read_text())
                if not self.run_paths(origin["run_id"]):
                    Path(origin["path"]).parent.mkdir(parents=True, exist_ok=True)
                    os.replace(data, origin["path"])
            shutil.rmtree(entry, ignore_errors=True)
            n += 1
        return n

    def vacuum(self) -> int:
        """Undo or remove what interrupted writes left (as on open), under the lock."""
        with self.lock():
            return self._recover()

    # ------------------------------------------------------------------ runs
    def run_paths(self, run_id: str) -> list[Path]:
        """Folders holding ``run_id`` (one, or none; more only if something went wrong outside)."""
        return sorted(self.root.glob(_RUN_GLOB.format(run_id=path_component(run_id))))

    def _to_trash(self, path: Path, run_id: str) -> Path:
        """Move a run's folder aside, noting where it came from (so that a crash can put it back)."""
        entry = self.root / ".trash" / uuid.uuid4().hex
        entry.mkdir()
        (entry / "origin.json").write_text(json.dumps({"run_id": run_id, "path": str(path)}))
        os.replace(path, entry / "data")
        return entry

    def _write_run(self, run_id: str, launcher_id: str, shot_count: int,
                   objects: Iterable[tuple[str, bytes]]) -> Path:
        """Stage the run's files, move the old version aside, rename the new one into place."""
        final = self.run_path(launcher_id, shot_count, run_id)
        with self._writing():
            stage = Path(tempfile.mkdtemp(dir=self.root / ".staging"))
            moved: list[Path] = []
            try:
                for name, data in objects:
                    (stage / name).write_bytes(data)
                for old in self.run_paths(run_id):
                    moved.append(self._to_trash(old, run_id))
                final.parent.mkdir(parents=True, exist_ok=True)
                os.replace(stage, final)
            except BaseException:
                shutil.rmtree(stage, ignore_errors=True)
                self._recover()
                raise
            for entry in moved:
                shutil.rmtree(entry, ignore_errors=True)
        return final

    def delete_run(self, run_id: str) -> bool:
        with self._writing():
            paths = self.run_paths(run_id)
            for p in paths:
                entry = self.root / ".trash" / uuid.uuid4().hex
                os.replace(p, entry)
                shutil.rmtree(entry, ignore_errors=True)
        return bool(paths)

    # ------------------------------------------------------------------ views
    def _view_sources(self, con) -> dict[str, str]:
        """Each dataset's files by glob (its empty schema file before the first run)."""
        out = {}
        for name in DATASETS:
            pattern = _DATASET_GLOB.format(name=name)
            if next(iter(self.root.glob(pattern)), None) is not None:
                out[name] = f"read_parquet({sql_string(f'{self.root}/{pattern}')}, union_by_name=true)"
            else:
                out[name] = f"read_parquet({sql_string(self._schema_file(name))})"
        for name in FLEET_SCHEMAS:
            path = self._location(fleet_key(name))
            schema_file = sql_string(self._schema_file(name))
            # with the empty schema file, by name: a file written before a column was added reads it as null
            out[name] = (f"read_parquet([{sql_string(path)}, {schema_file}], union_by_name=true)" if path.exists()
                         else f"read_parquet({schema_file})")
        return out

    def _write_database(self) -> None:
        """(Re)write ``bore.duckdb`` with the views, atomically. The views read globs, so their text
        changes only when a dataset gets its first file: when it is unchanged (``bore.duckdb.views``
        holds its hash, written after the database) the file is left as it is (saves ~0.1 s a write)."""
        target = self.root / "bore.duckdb"
        stmts = self._view_statements(None)
        digest = hashlib.sha256("\n".join(stmts).encode()).hexdigest()
        stamp = self.root / "bore.duckdb.views"
        if target.exists() and stamp.exists() and stamp.read_text().strip() == digest:
            return
        fd, tmp = tempfile.mkstemp(dir=self.root / ".staging", suffix=".duckdb")
        os.close(fd)
        os.unlink(tmp)
        try:
            con = duckdb.connect(tmp)
            for stmt in stmts:
                con.execute(stmt)
            con.close()
            os.replace(tmp, target)
            atomic_write_bytes(stamp, (digest + "\n").encode())
        finally:
            for p in (tmp, tmp + ".wal"):
                if os.path.exists(p):
                    os.unlink(p)
