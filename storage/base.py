"""The store interface (:class:`BoreStore`) and everything the stores have in common.

Two stores implement it: the folder store (``storage.store.Store``) and the S3 object store
(``storage.objectstore.ObjectStore``). Both keep the same layout relative to their root and the same
committed state, a manifest (storage/manifest.py; layout and guarantees: docs/storage.md). What they
share lives here once: writing a run or a launcher's fleet results as new write-once objects plus
operations on the manifest, reading a run's files and a launcher's fleet files, splitting the old
layout's fleet files by launcher, the required-tables check, serialising tables to Parquet, snapshots,
and the views and ``query`` (storage/querying.py). A store provides only what differs: where a key is
(:meth:`_location`), how an object is opened and staged, its last committed state (:meth:`_state`),
how a transaction commits (:meth:`_transaction`: the folder store under its lock, S3 by a conditional
PUT), its refresh lease (:meth:`refresh_lease`), and what each view reads from (:meth:`_view_sources`).

**Identities.** Partition folders name ids by ``storage.ids.encode_id`` (reversible, injective); the
views read ``run_id``, ``launcher_id`` and ``shot_count`` from the data files (``hive_partitioning =
false``), never from folder names. A run_id is one run in the whole store: writing it under another
launcher than the one it is stored under is refused (``write_run(..., allow_move=True)`` moves it),
checked against the very manifest the commit replaces.

**Reading.** Every read works on one :class:`StoreState` (one manifest), taken without any lock: each
query (or, inside ``with store.snapshot():``, every query and read of that block) sees one committed
state whole. ``query`` runs ONE read-only statement on a sandboxed connection (``storage.sandbox``).
"""
from __future__ import annotations

import abc
import itertools
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, ContextManager, Iterable, Iterator, Mapping, Union

from analytics.errors import StoreError

from .layout import check_move, fleet_file, is_private, run_key
from .manifest import LEGACY_FLEET, AddRun, Changes, DropRun, Manifest, PutFleet, ReplaceLegacyFleet, new_version
from .querying import VIEW_SQL, Querying, sql_string
from .views import DATASETS, FLEET_DATASETS, OPTIONAL_DATASETS

if TYPE_CHECKING:  # pyarrow is loaded by what writes or returns Arrow, never to read a query's rows
    import pyarrow as pa


def __getattr__(name: str):
    if name == "VIEW_SCHEMAS":  # every view's Arrow schema, built when asked for (storage.querying)
        from . import querying

        return querying.VIEW_SCHEMAS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["BoreStore", "FleetEntry", "RunEntry", "check_move", "check_tables", "StoreState", "VIEW_SCHEMAS",
           "VIEW_SQL", "Location", "parquet_bytes", "run_key", "sql_string"]

#: Where an object is: a ``Path`` in the folder store, a ``bucket/key`` string on S3.
Location = Union[Path, str]


@dataclass(frozen=True)
class RunEntry:
    """One stored run as a state lists it: its keys and where its current version is. ``files``: the
    objects of that version (None: every dataset of ``storage.tables.DATASETS`` but the ones added since
    such entries were written, ``storage.views.OPTIONAL_DATASETS``, and the run's files)."""
    launcher_id: str
    shot_count: int
    location: Location
    files: tuple[str, ...] | None = None

    def has(self, name: str) -> bool:
        if self.files is None:
            return name.removesuffix(".parquet") not in OPTIONAL_DATASETS
        return name in self.files


@dataclass(frozen=True)
class FleetEntry:
    """One launcher's fleet results as a state lists them: ``version`` changes with every write of
    them; ``files`` where each dataset (and private file) is."""
    version: str
    files: Mapping[str, Location]


@dataclass(frozen=True)
class StoreState:
    """A committed state of a store (one manifest). ``token`` identifies it (two states with equal
    tokens are the same); ``fleet``: each launcher's fleet results (the old layout's files, every
    launcher in each, under ``storage.manifest.LEGACY_FLEET``); ``cache``: what a store keeps with it."""
    token: Any
    runs: Mapping[str, RunEntry]
    fleet: Mapping[str, FleetEntry]
    cache: dict = field(default_factory=dict, compare=False)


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


class BoreStore(Querying, abc.ABC):
    """A store of inspection runs and per-launcher fleet datasets, queried with DuckDB SQL over its
    views (``runs``, ``poses``, ``deviation``, ``straightness``, ``region_summary``, ``wear_trends``,
    ``alerts``, ``findings``, ``wear_rate_map``, ``maintenance_plan``, ...)."""

    #: Where the store is, as users name it: the folder (``Path``) or the ``s3://bucket/prefix`` URL.
    root: Location
    #: How long a replaced version stays for readers still on an older state (seconds).
    grace_s: float = 900.0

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
    def _state(self) -> StoreState:
        """The last committed state, read without any lock."""

    @abc.abstractmethod
    def _transaction(self) -> ContextManager[Changes]:
        """A transaction: objects staged in the block (:meth:`_stage`) and operations added to it are
        committed when it ends (replayed on the latest manifest), or the staged objects are removed if
        it raises (a refusal by an operation included)."""

    @abc.abstractmethod
    def _stage(self, txn: Changes, key: str, data: bytes) -> None:
        """Write a new object at ``key`` (relative to the root) for ``txn`` to commit; nothing names it
        until the commit."""

    @abc.abstractmethod
    def refresh_lease(self, launcher_id: str, wait_s: float) -> ContextManager[Any]:
        """Hold the launcher's refresh lease for the block (one refresh of a launcher at a time across
        processes and hosts), waiting up to ``wait_s`` seconds for another holder (``LeaseTimeout``)."""

    @abc.abstractmethod
    def vacuum(self) -> int:
        """Remove what interrupted writes left behind; returns how many leftovers were removed."""

    @abc.abstractmethod
    def _view_sources(self, con, state: StoreState) -> dict[str, str]:
        """For every view of ``storage.views.VIEW_COLUMNS``, the SQL it selects from on DuckDB connection
        ``con`` for ``state`` (a ``read_parquet(...)`` call, or a relation registered on ``con``)."""

    @abc.abstractmethod
    def _filesystem(self):
        """The ``pyarrow.fs`` file system the locations are on."""

    def _public(self, location: Location) -> Location:
        """A location as ``write_run`` returns it (the S3 store: an ``s3://`` URL)."""
        return location

    def _view_files(self, state: StoreState) -> list[str]:
        """The local files the views of ``state`` read (the only files a query may open)."""
        return []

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

    def state(self) -> StoreState:
        """The committed state reads use now: the snapshot's inside ``with self.snapshot():``, else the
        latest (its runs and each launcher's fleet results, without reading any of them)."""
        return self._read_state()

    @contextmanager
    def snapshot(self) -> Iterator[StoreState]:
        """Inside the block, every ``query``, ``read_run_table``, ``read_run_bytes``, ``run_paths``,
        ``read_fleet`` and ``fleet_entry`` of this store object (in this thread) reads the state
        committed when the block was entered, whatever is written meanwhile. Nested blocks keep the
        outer snapshot. Writes are not affected: they always apply to the latest committed state. A
        snapshot is good for the store's grace period (replaced versions stay ``grace_s`` seconds)."""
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

    def _add_run(self, txn: Changes, run_id: str, launcher_id: str, shot_count: int, objects, allow_move: bool) -> str:
        rel = f"{run_key(launcher_id, shot_count, run_id)}/v={new_version()}"
        names = []
        for name, data in objects:
            self._stage(txn, f"{rel}/{name}", data)
            names.append(name)
        txn.ops.append(AddRun(run_id, launcher_id, int(shot_count), rel, names, allow_move))
        return rel

    def write_run(self, run_id: str, launcher_id: str, shot_count: int, tables: dict[str, pa.Table],
                  files: dict[str, bytes], allow_move: bool = False) -> Location:
        """Write one run's tables (every dataset of ``storage.tables.DATASETS``) and files as a new
        version, and make it the current one in one commit. Returns where the run now is. A run_id
        stored under another launcher is refused (``StoreError`` naming both) unless ``allow_move``;
        the rule is checked against the state the commit replaces, and a refused write leaves nothing."""
        check_tables(run_id, launcher_id, shot_count, tables)
        # lazily, one table's Parquet bytes at a time
        objects = itertools.chain(((f"{name}.parquet", parquet_bytes(t)) for name, t in tables.items()),
                                  files.items())
        with self._transaction() as txn:
            rel = self._add_run(txn, run_id, launcher_id, shot_count, objects, allow_move)
        return self._public(self._location(rel))

    def write_runs(self, runs: Iterable[tuple[str, str, int, dict[str, pa.Table], dict[str, bytes]]],
                   allow_move: bool = False) -> list[Location]:
        """``write_run`` for each ``(run_id, launcher_id, shot_count, tables, files)``, in ONE commit
        (for bulk loads such as ``bore bench fleet``)."""
        rels = []
        with self._transaction() as txn:
            for run_id, launcher_id, shot_count, tables, files in runs:
                check_tables(run_id, launcher_id, shot_count, tables)
                objects = itertools.chain(((f"{n}.parquet", parquet_bytes(t)) for n, t in tables.items()),
                                          files.items())
                rels.append(self._add_run(txn, run_id, launcher_id, shot_count, objects, allow_move))
        return [self._public(self._location(r)) for r in rels]

    def delete_run(self, run_id: str) -> bool:
        """Remove a run from the store (its files go after the grace period); True if it was there."""
        op = DropRun(run_id)
        with self._transaction() as txn:
            txn.ops.append(op)
        return op.present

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

    # ------------------------------------------------------------------ fleet results, per launcher
    def fleet_entry(self, launcher_id: str, state: StoreState | None = None) -> FleetEntry | None:
        """The launcher's fleet results in ``state`` (default: the snapshot's, else the latest)."""
        return (state or self._read_state()).fleet.get(launcher_id)

    def read_fleet(self, launcher_id: str, name: str, state: StoreState | None = None):
        """Fleet dataset ``name`` of one launcher (a table with the dataset's columns), or its private
        file ``name`` (``_...``: bytes), as ``state`` has it; None if never written."""
        import pyarrow.parquet as pq

        from .fleet import conform

        entry = self.fleet_entry(launcher_id, state)
        location = entry.files.get(name) if entry else None
        if location is None:
            return None
        with self._open(location) as fh:
            return fh.read() if is_private(name) else conform(name, pq.ParquetFile(fh).read())

    def read_fleet_all(self, name: str, state: StoreState | None = None, exclude: Iterable[str] = (),
                       columns: list[str] | None = None) -> pa.Table:
        """Fleet dataset ``name`` of every launcher but ``exclude``, in one table (the files read in
        parallel, without building the views)."""
        import pyarrow.dataset as ds

        from .fleet import FLEET_SCHEMAS

        state = state or self._read_state()
        skip = set(exclude)
        files = [str(e.files[name]) for lid, e in sorted(state.fleet.items()) if lid not in skip and name in e.files]
        schema = FLEET_SCHEMAS[name]
        if not files:
            return schema.empty_table().select(columns or schema.names)
        return ds.dataset(files, schema=schema, format="parquet", filesystem=self._filesystem()).to_table(columns=columns)

    def write_fleet(self, tables: Mapping[str, Any], launcher_id: str | None = None,
                    expect: str | None = None) -> str | None:
        """Replace datasets of one launcher's fleet results (``tables``: name -> table with that
        dataset's columns, or a private name ``_...`` -> bytes), keeping its other datasets, in one
        commit of new write-once files. ``expect``: the launcher's entry version the tables were
        computed from (``""``: none yet); another write of the launcher in between makes the commit a
        ``storage.manifest.FleetConflict`` (None: no such condition). Returns the new version.
        ``launcher_id`` None: each launcher of the tables' ``launcher_id`` column, one commit each."""
        import pyarrow as pa
        import pyarrow.compute as pc

        from .fleet import conform

        if launcher_id is None:
            launchers = sorted({lid for t in tables.values() if isinstance(t, pa.Table)
                                for lid in pc.unique(t["launcher_id"]).to_pylist() if lid is not None})
            for lid in launchers:
                self.write_fleet({n: t.filter(pc.equal(t["launcher_id"], lid)) for n, t in tables.items()
                                  if isinstance(t, pa.Table)}, lid)
            return None
        unknown = [n for n in tables if not is_private(n) and n not in FLEET_DATASETS]
        if unknown:
            raise StoreError(f"unknown fleet dataset(s) {unknown}; expected {sorted(FLEET_DATASETS)}")
        version = new_version()
        with self._transaction() as txn:
            files = {}
            for name, value in tables.items():
                data = bytes(value) if is_private(name) else parquet_bytes(conform(name, value))
                files[name] = fleet_file(launcher_id, version, name)
                self._stage(txn, files[name], data)
            txn.ops.append(PutFleet(launcher_id, files, version, expect))
        return version

    def _split_legacy_fleet(self, txn: Changes, base: Manifest) -> None:
        """When ``base`` still has the old layout's fleet files (every launcher in each), stage them
        split by launcher and put the operation that swaps them in first (storage/manifest.py)."""
        legacy = base.fleet.get(LEGACY_FLEET)
        if legacy is None or any(isinstance(op, ReplaceLegacyFleet) and op.legacy == legacy for op in txn.ops):
            return
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        from .fleet import conform

        version = new_version()
        entries: dict[str, dict[str, str]] = {}
        for name, rel in sorted(legacy["files"].items()):
            location = self._location(rel)
            if name not in FLEET_DATASETS or not self._exists(location):
                continue
            with self._open(location) as fh:
                table = conform(name, pq.ParquetFile(fh).read())
            for lid in pc.unique(table["launcher_id"]).to_pylist():
                if lid is None:
                    continue
                path = fleet_file(lid, version, name)
                self._stage(txn, path, parquet_bytes(table.filter(pc.equal(table["launcher_id"], lid))))
                entries.setdefault(lid, {})[name] = path
        txn.ops.insert(0, ReplaceLegacyFleet(legacy, entries, version))

    # ------------------------------------------------------------------ views
    def _dataset_files(self, state: StoreState) -> dict[str, list[str]]:
        """Every view's files in ``state``: each current run's file of the dataset, each launcher's."""
        out = {name: sorted(f"{e.location}/{name}.parquet" for e in state.runs.values() if e.has(f"{name}.parquet"))
               for name in DATASETS}
        for name in FLEET_DATASETS:
            out[name] = sorted(str(e.files[name]) for e in state.fleet.values() if name in e.files)
        return out
