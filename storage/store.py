"""The folder store: Parquet datasets on disk, DuckDB views over them (a :class:`storage.base.BoreStore`).

Layout (every run version in its own immutable folder, partitioned by launcher and shot count,
``storage.base.run_key``; ids encoded by ``storage.ids.encode_id``)::

    STORE/
      manifest.json        THE committed state: which version of each run and fleet dataset is current
                           (storage/manifest.py); replaced atomically by every commit
      runs/launcher_id=L01/shot_count=600/run_id=L01-000600-a/v=<version>/
          runs.parquet poses.parquet deviation.parquet straightness.parquet region_summary.parquet
          config.json   (the effective configuration, its hash and the software versions)
          run.json profile.json   (copies of the run's own metadata and design profile)
      fleet/<dataset>/<version>.parquet  (storage/fleet.py)
      _schema/<dataset>.parquet   (empty files giving each dataset's columns; _schema/DIGEST says of
                                   which columns, storage.views.SCHEMA_DIGEST)
      bore.duckdb, _current.parquet   (the views for opening with DuckDB directly, storage/userdb.py)
      .lock                       (one writer at a time; readers never take it)
      .staging/                   (intents of writes in progress)

**Commits (Iceberg-style).** A writer takes the lock, recovers (below), writes the new version's files
into a NEW folder ``v=<version>/`` (nothing a reader can see yet: no manifest names it), then replaces
``manifest.json`` (temp file, fsync, rename). That rename is the commit: one atomic switch, so a
reader sees the old version of a run or the new one whole, never the runs row of one with the poses
of the other, and never a folder moved away under it. The version replaced goes to the manifest's
``retired`` list and stays on disk :attr:`Store.grace_s` seconds (15 minutes by default) for readers
still on an older manifest; a later writer deletes it. Re-ingesting replaces; a run moving partition
(a corrected shot count) is one switch too.

**Readers** take no lock and never wait for a writer: a query reads ``manifest.json`` (a few kB),
and builds its views from that one manifest (explicit file lists, ``hive_partitioning = false``: the
ids come from the data). While the manifest's bytes are unchanged the query reuses a cached,
sandboxed connection (``storage.sandbox``). ``with store.snapshot():`` pins one manifest for a block
of reads (``storage.base.BoreStore.snapshot``).

**Crash safety.** A ``kill -9`` at any moment leaves the last committed manifest, which names only
complete versions. Before writing its files a writer records an intent (``.staging/<version>.intent``,
the paths it will create); the next writer (any write, or :meth:`Store.vacuum`) removes the paths of
intents that no manifest names, and brings ``bore.duckdb`` up to date if the crash came between
the commit and its refresh. Data files are written without fsync (a process crash cannot lose them once
written; after a power loss the file system's ordering decides); the manifest is fsynced.

**Stores of the old layout** (run files directly in ``run_id=<lossy encoding>/``, no manifest) keep
every run: readers list their folders and read the ids from ``runs.parquet``; the first writer
commits that list as the first manifest, and the folders stay where they are (storage/manifest.py).

**Any root works**: quotes, brackets, spaces, ``*``, Unicode. No glob runs over the root; file paths
reach DuckDB escaped (``storage.sandbox.duckdb_path``) and as SQL literals (``sql_string``).
"""
from __future__ import annotations

import fcntl
import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Iterator

import duckdb

from analytics.errors import StoreError

from .base import VIEW_SQL, BoreStore, RunEntry, StoreState, check_tables, parquet_bytes, sql_string
from .files import atomic_write_bytes
from .manifest import MANIFEST, Changes, Manifest, legacy_manifest, legacy_origin, new_version
from .sandbox import duckdb_path
from .views import DATASETS, FLEET_DATASETS, SCHEMA_DIGEST, VIEW_COLUMNS

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = ["Store", "VIEW_SQL"]


class Store(BoreStore):
    """A store folder. Opening it creates it when missing; it takes no lock and repairs nothing (the
    next writer does). ``grace_s``: how long a replaced version stays for readers still using it."""

    reuse_connection = True  # the views read files by path (see BoreStore.reuse_connection)
    grace_s: float = 900.0

    def __init__(self, root: str | os.PathLike, *, grace_s: float | None = None):
        self.root = Path(root).absolute()
        if grace_s is not None:
            self.grace_s = float(grace_s)
        if self.root.exists() and not self.root.is_dir():
            raise StoreError("exists and is not a folder", file=str(self.root))
        try:
            for sub in ("runs", "fleet", "_schema", ".staging"):
                (self.root / sub).mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise StoreError(f"cannot create the store: {exc.strerror}", file=str(self.root)) from None
        self._write_schema_files()
        self._last: tuple[bytes, StoreState] | None = None

    def _write_schema_files(self) -> None:
        """Write ``_schema/`` (the empty files of every view's columns) when it is not of this
        version's columns: ``_schema/DIGEST`` names them (``storage.views.SCHEMA_DIGEST``), so
        opening a store whose files are current reads one small file and loads no pyarrow."""
        stamp = self.root / "_schema" / "DIGEST"
        try:
            current = stamp.read_text().strip() == SCHEMA_DIGEST
        except OSError:
            current = False
        if current and all(self._schema_file(name).exists() for name in VIEW_COLUMNS):
            return
        import pyarrow.parquet as pq

        from .views import arrow_schema

        for name, columns in VIEW_COLUMNS.items():
            path, schema = self._schema_file(name), arrow_schema(columns)
            if not path.exists() or pq.read_schema(path) != schema:
                atomic_write_bytes(path, parquet_bytes(schema.empty_table()))
        try:
            atomic_write_bytes(stamp, (SCHEMA_DIGEST + "\n").encode())
        except OSError:  # a store this process may not write (reader credentials): checked again next time
            pass

    def _schema_file(self, name: str) -> Path:
        """The empty Parquet file giving dataset ``name``'s columns (fleet datasets: ``fleet_<name>``)."""
        return self.root / "_schema" / f"{'fleet_' if name in FLEET_DATASETS else ''}{name}.parquet"

    # ------------------------------------------------------------------ objects
    def _location(self, key: str) -> Path:
        return self.root / key

    def _exists(self, location) -> bool:
        return Path(location).exists()

    def _open(self, location):
        import pyarrow as pa

        return pa.OSFile(str(location), "rb")

    def _put(self, location, data: bytes) -> None:
        atomic_write_bytes(Path(location), data)

    # ------------------------------------------------------------------ the committed state
    def _manifest(self) -> tuple[bytes | None, Manifest]:
        """The raw and parsed manifest (no manifest yet: ``None`` and the old layout's runs)."""
        try:
            raw = (self.root / MANIFEST).read_bytes()
        except FileNotFoundError:
            return None, legacy_manifest(self.root)
        return raw, Manifest.loads(raw, str(self.root / MANIFEST))

    def _to_state(self, man: Manifest) -> StoreState:
        runs = {rid: RunEntry(r["launcher_id"], int(r["shot_count"]), self.root / r["path"],
                              tuple(r["files"]) if r.get("files") is not None else None)
                for rid, r in man.runs.items()}
        return StoreState(man.commit, runs, {name: self.root / p for name, p in man.fleet.items()})

    def _state(self) -> StoreState:
        try:
            raw = (self.root / MANIFEST).read_bytes()
        except FileNotFoundError:
            return self._to_state(legacy_manifest(self.root))
        last = self._last
        if last is not None and last[0] == raw:
            return last[1]
        state = self._to_state(Manifest.loads(raw, str(self.root / MANIFEST)))
        self._last = (raw, state)
        return state

    # ------------------------------------------------------------------ locking, commits, recovery
    @contextmanager
    def lock(self) -> Iterator[None]:
        """Exclusive writer lock on the store (blocks until free). Readers never take it."""
        with open(self.root / ".lock", "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    @contextmanager
    def _transaction(self) -> Iterator["Changes"]:
        """Lock, recover, and hand out the latest manifest to change; commit when the block ends
        (if anything changed), or undo what it wrote if it raises."""
        with self.lock():
            txn = Changes(self.root, self._recover())
            try:
                yield txn
                if txn.changed:
                    self._commit(txn)
            except BaseException:
                self._undo_intents()
                raise
            for intent in txn.intents:
                intent.unlink(missing_ok=True)

    def _commit(self, txn: "Changes") -> Manifest:
        """Replace ``manifest.json`` (the switch), then refresh ``bore.duckdb`` (storage/userdb.py; if
        that fails, the run is stored all the same and the next writer refreshes it). Versions retired
        more than ``grace_s`` ago are deleted first (only a snapshot held longer still reads them)."""
        now = time.time()
        old = txn.base
        expired = [r for r in old.retired if now - float(r["since"]) > self.grace_s]
        for r in expired:
            self._remove(r["path"])
        retired = [r for r in old.retired if r not in expired] + [{"path": p, "since": now} for p in txn.retire]
        new = Manifest(old.generation + 1, new_version(), txn.runs, txn.fleet, retired)
        atomic_write_bytes(self.root / MANIFEST, new.dumps())
        from . import userdb

        try:
            userdb.refresh(self, new)
        except (OSError, duckdb.Error):
            pass  # bore.duckdb is derived: its stamp still names the old commit, so _recover redoes it
        return new

    def _remove(self, rel: str) -> None:
        """Delete a version (a folder ``v=...``, a fleet file, or a run folder of the old layout: its
        files only, since new versions may live below it), then the partition folders left empty."""
        path = self.root / rel
        if path.is_file():
            path.unlink(missing_ok=True)
        elif path.name.startswith("v="):
            shutil.rmtree(path, ignore_errors=True)
        elif path.is_dir():
            for f in path.iterdir():
                if f.is_file():
                    f.unlink(missing_ok=True)
        parent = path if path.is_dir() else path.parent
        while parent not in (self.root / "runs", self.root / "fleet") and self.root in parent.parents:
            try:
                parent.rmdir()
            except OSError:
                break
            parent = parent.parent

    def _undo_intents(self) -> int:
        """Remove what intents of unfinished writes created and no committed manifest names."""
        _, man = self._manifest()
        keep = man.referenced()
        n = 0
        for intent in sorted((self.root / ".staging").glob("*.intent")):
            try:
                paths = intent.read_text("utf-8").splitlines()
            except OSError:
                paths = []
            for rel in paths:
                if rel and rel not in keep and (self.root / rel).exists():
                    self._remove(rel)
                    n += 1
            intent.unlink(missing_ok=True)
        return n

    def _recover(self, counts: list | None = None) -> Manifest:
        """Under the lock: commit the old layout's state if there is no manifest yet, undo interrupted
        writes, bring ``bore.duckdb`` up to date. Returns the latest manifest; appends the number of
        leftovers removed to ``counts``."""
        raw, man = self._manifest()
        if raw is None:
            man = self._migrate()
        n = self._undo_intents()
        for tmp in [*(self.root / ".staging").iterdir(), *self.root.glob(".*.tmp")]:  # a bore.duckdb, a manifest
            shutil.rmtree(tmp, ignore_errors=True) if tmp.is_dir() else tmp.unlink(missing_ok=True)
            n += 1
        if counts is not None:
            counts.append(n)
        from . import userdb

        if not userdb.up_to_date(self.root, man):
            userdb.refresh(self, man)
        return man

    def _migrate(self) -> Manifest:
        """The first commit of a store without a manifest: its runs as they are (storage/manifest.py),
        after putting back the run folders an interrupted replace of the old layout left in ``.trash/``."""
        for r in legacy_manifest(self.root).runs.values():
            if r["path"].startswith(".trash/"):
                data = self.root / r["path"]
                origin = legacy_origin(self.root, data.parent)
                origin.parent.mkdir(parents=True, exist_ok=True)
                os.replace(data, origin)
        shutil.rmtree(self.root / ".trash", ignore_errors=True)
        man = legacy_manifest(self.root)
        new = Manifest(1, new_version(), man.runs, man.fleet, [])
        atomic_write_bytes(self.root / MANIFEST, new.dumps())
        return new

    def vacuum(self) -> int:
        """Under the lock: undo interrupted writes (as every writer does), delete retired versions
        older than the grace period, and delete version folders and fleet files no manifest names
        (leftovers of writes killed before they recorded their intent). Returns how many were removed."""
        with self.lock():
            counts: list = []
            man = self._recover(counts)
            n = counts[0]
            keep = man.referenced()
            now = time.time()
            expired = [r for r in man.retired if now - float(r["since"]) > self.grace_s]
            stray = [p.relative_to(self.root).as_posix() for p in self.root.glob("runs/*/*/*/v=*")]
            stray += [p.relative_to(self.root).as_posix() for p in self.root.glob("fleet/*/*.parquet")]
            stray = [p for p in stray if p not in keep]
            for rel in [r["path"] for r in expired] + stray:
                self._remove(rel)
            if expired:
                new = Manifest(man.generation + 1, new_version(), man.runs, man.fleet,
                               [r for r in man.retired if r not in expired])
                atomic_write_bytes(self.root / MANIFEST, new.dumps())
                from . import userdb

                userdb.refresh(self, new)
            return n + len(expired) + len(stray)

    # ------------------------------------------------------------------ runs
    def _write_run(self, run_id: str, launcher_id: str, shot_count: int,
                   objects: Iterable[tuple[str, bytes]], allow_move: bool) -> Path:
        with self._transaction() as txn:
            return txn.add_run(run_id, launcher_id, shot_count, objects, allow_move)

    def write_runs(self, runs, allow_move: bool = False) -> list[Path]:
        """Many runs in one commit (``BoreStore.write_runs``)."""
        out = []
        with self._transaction() as txn:
            for run_id, launcher_id, shot_count, tables, files in runs:
                check_tables(run_id, launcher_id, shot_count, tables)
                objects = [(f"{name}.parquet", parquet_bytes(t)) for name, t in tables.items()] + list(files.items())
                out.append(txn.add_run(run_id, launcher_id, shot_count, objects, allow_move))
        return out

    def delete_run(self, run_id: str) -> bool:
        with self._transaction() as txn:
            return txn.drop_run(run_id)

    def write_fleet(self, tables: dict[str, "pa.Table"], launcher_id: str | None = None) -> None:
        """Replace ``launcher_id``'s rows (or all rows) of fleet datasets: each dataset a new file, all
        committed in one switch, merged with the latest committed state under the lock."""
        with self._transaction() as txn:
            for name, data in self._merged_fleet(tables, launcher_id, self._to_state(txn.base)):
                txn.put_fleet(name, data)

    # ------------------------------------------------------------------ views
    def _view_sources(self, con, state: StoreState) -> dict[str, str]:
        """Each dataset's files, listed (its empty schema file before the first run)."""
        out = {}
        for name, files in self._dataset_files(state).items():
            if files:
                listed = ", ".join(sql_string(duckdb_path(f)) for f in files)
                out[name] = f"read_parquet([{listed}], hive_partitioning = false, union_by_name = true)"
            else:
                out[name] = f"read_parquet({sql_string(duckdb_path(str(self._schema_file(name))))})"
        return out

    def _dataset_files(self, state: StoreState) -> dict[str, list[str]]:
        out = {name: sorted(f"{e.location}/{name}.parquet" for e in state.runs.values() if e.has(f"{name}.parquet"))
               for name in DATASETS}
        for name in FLEET_DATASETS:
            loc = state.fleet.get(name)
            out[name] = [str(loc)] if loc is not None else []
        return out

    def _view_files(self, state: StoreState) -> list[str]:
        files = [f for fs in self._dataset_files(state).values() for f in fs]
        return files + [str(self._schema_file(name)) for name in VIEW_COLUMNS]
