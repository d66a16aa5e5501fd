"""The folder store: Parquet datasets on disk, DuckDB views over them (a :class:`storage.base.BoreStore`).

Layout (docs/storage.md; every run version and every write of a launcher's fleet results in its own
write-once folder; ids encoded by ``storage.ids.encode_id``)::

    STORE/
      manifest.json        THE committed state (storage/manifest.py); replaced atomically by every commit
      runs/launcher_id=L01/shot_count=600/run_id=L01-000600-a/v=<version>/
          runs.parquet poses.parquet deviation.parquet straightness.parquet region_summary.parquet
          config.json   (the effective configuration, its hash and the software versions)
          run.json profile.json   (copies of the run's own metadata and design profile)
      fleet/launcher_id=L01/v=<version>/<dataset>.parquet, _refresh.bin   (storage/fleet.py)
      _schema/<dataset>.parquet   (empty files giving each dataset's columns; _schema/DIGEST says of
                                   which columns, storage.views.SCHEMA_DIGEST)
      bore.duckdb, _current.parquet   (the views for opening with DuckDB directly, storage/userdb.py)
      .lock                       (one writer at a time; readers never take it)
      .leases/<launcher>.lock     (one refresh of a launcher at a time, storage/lease.py)
      .staging/                   (intents of writes in progress)

**Commits.** A writer takes the lock, recovers (below), writes its new files into NEW folders (nothing
a reader can see yet: no manifest names them), makes them durable (each file, then its folder and the
folders it created, fsynced), then replaces ``manifest.json`` (temp file, fsync, rename, fsync of the
store folder). That rename is the commit: one atomic switch, so a reader sees the old version of a
run or the new one whole. Replaced versions go to the manifest's ``retired`` list and stay on disk
:attr:`Store.grace_s` seconds (15 minutes by default) for readers still on an older manifest; a
later writer deletes them. ``durable=False`` leaves out the fsyncs of the data files and folders
(docs/storage.md has the measured cost).

**Readers** take no lock and never wait for a writer: a query reads ``manifest.json`` and builds its
views from that one manifest (explicit file lists, ``hive_partitioning = false``: the ids come from
the data). While the manifest's bytes are unchanged the query reuses a cached, sandboxed connection.

**Crash safety.** A ``kill -9`` at any moment leaves the last committed manifest, which names only
complete versions. Before writing a folder a writer records an intent (``.staging/<id>.intent``, the
path it will create); the next writer (any write, or :meth:`Store.vacuum`) removes the paths of
intents that no manifest names, and brings ``bore.duckdb`` up to date if the crash came between the
commit and its refresh.

**Stores of older layouts** open as they are: without a manifest (run files directly in
``run_id=<lossy encoding>/``) readers list the run folders; a ``bore-store-manifest/1`` names one
fleet file per dataset holding every launcher. The first writer commits the runs as they are and
splits those fleet files by launcher (storage/manifest.py).

**Any root works**: quotes, brackets, spaces, ``*``, Unicode. No glob runs over the root; file paths
reach DuckDB escaped (``storage.sandbox.duckdb_path``) and as SQL literals (``sql_string``).
"""
from __future__ import annotations

import fcntl
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import duckdb

from analytics.errors import StoreError

from .base import VIEW_SQL, BoreStore, FleetEntry, RunEntry, StoreState, parquet_bytes, sql_string
from .files import atomic_write_bytes, fsync_dir, make_dirs, write_new_file
from .ids import encode_id
from .lease import file_lease
from .manifest import MANIFEST, Changes, Manifest, legacy_manifest, legacy_origin, new_version
from .sandbox import duckdb_path
from .views import FLEET_DATASETS, SCHEMA_DIGEST, VIEW_COLUMNS

__all__ = ["Store", "VIEW_SQL"]


class Store(BoreStore):
    """A store folder. Opening it creates it when missing; it takes no lock and repairs nothing (the
    next writer does). ``grace_s``: how long a replaced version stays for readers still using it;
    ``durable``: fsync a commit's data files and folders before the manifest that names them."""

    reuse_connection = True  # the views read files by path (see Querying.reuse_connection)

    def __init__(self, root: str | os.PathLike, *, grace_s: float | None = None, durable: bool = True):
        self.root = Path(root).absolute()
        self.durable = bool(durable)
        if grace_s is not None:
            self.grace_s = float(grace_s)
        if self.root.exists() and not self.root.is_dir():
            raise StoreError("exists and is not a folder", file=str(self.root))
        try:
            for sub in ("runs", "fleet", "_schema", ".staging", ".leases"):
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

    def _filesystem(self):
        import pyarrow.fs as pafs

        return pafs.LocalFileSystem()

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
        fleet = {lid: FleetEntry(e["version"], {n: self.root / p for n, p in e["files"].items()})
                 for lid, e in man.fleet.items()}
        return StoreState(man.commit, runs, fleet)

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

    def refresh_lease(self, launcher_id: str, wait_s: float):
        return file_lease(self.root / ".leases" / f"{encode_id(launcher_id)}.lock", launcher_id, wait_s)

    @contextmanager
    def _transaction(self) -> Iterator[Changes]:
        """Lock, recover, and hand out a transaction; commit it on the latest manifest when the block
        ends (if anything changed), or undo what it wrote if it raises."""
        with self.lock():
            base = self._recover()
            txn = Changes()
            try:
                yield txn
                if txn.changed:
                    self._split_legacy_fleet(txn, base)
                    new, expired = txn.apply(base, self.grace_s)
                    self._commit(txn, new, expired)
            except BaseException:
                self._undo_intents()
                raise
            for intent in txn.intents:
                intent.unlink(missing_ok=True)

    def _stage(self, txn: Changes, key: str, data: bytes) -> None:
        """Write a new file of a new version folder (``.../v=<version>/<name>``); the folder's intent
        is recorded before it is created."""
        folder_rel, _, name = key.rpartition("/")
        folder = self.root / folder_rel
        if folder_rel not in txn.staged:
            intent = self.root / ".staging" / f"{new_version()}.intent"
            intent.write_bytes((folder_rel + "\n").encode("utf-8"))  # one small write: whole or absent after a kill
            txn.intents.append(intent)
            txn.staged.append(folder_rel)
            txn.dirs.extend(make_dirs(folder))
        write_new_file(folder / name, data, fsync=self.durable)

    def _commit(self, txn: Changes, new: Manifest, expired: list[str]) -> None:
        """Make the staged folders durable, replace ``manifest.json`` (the switch), refresh
        ``bore.duckdb`` (storage/userdb.py; if that fails, the next writer redoes it), then delete the
        versions whose grace period is over."""
        if self.durable:
            for d in dict.fromkeys([*(self.root / s for s in txn.staged), *(d.parent for d in txn.dirs)]):
                fsync_dir(d)
        atomic_write_bytes(self.root / MANIFEST, new.dumps())
        fsync_dir(self.root)
        from . import userdb

        try:
            userdb.refresh(self, new)
        except (OSError, duckdb.Error):
            pass  # bore.duckdb is derived: its stamp still names the old commit, so _recover redoes it
        for rel in expired:
            self._remove(rel)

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
        keep |= {p.rpartition("/")[0] for p in keep}  # a fleet file keeps its version folder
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
        fsync_dir(self.root)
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
            stray = [p.relative_to(self.root).as_posix() for p in self.root.glob("runs/*/*/*/v=*")]
            stray += [p.relative_to(self.root).as_posix() for p in self.root.glob("fleet/*/v=*/*")]
            stray += [p.relative_to(self.root).as_posix() for p in self.root.glob("fleet/*/*.parquet")]
            stray = [p for p in stray if p not in keep]
            for rel in stray:
                self._remove(rel)
            txn = Changes()
            new, expired = txn.apply(man, self.grace_s)
            if expired:
                atomic_write_bytes(self.root / MANIFEST, new.dumps())
                fsync_dir(self.root)
                from . import userdb

                userdb.refresh(self, new)
                for rel in expired:
                    self._remove(rel)
            return n + len(expired) + len(stray)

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

    def _view_files(self, state: StoreState) -> list[str]:
        files = [f for fs in self._dataset_files(state).values() for f in fs]
        return files + [str(self._schema_file(name)) for name in VIEW_COLUMNS]
