"""The store on S3-compatible object storage (MinIO, AWS S3, moto): ``s3://bucket/prefix`` (a
:class:`storage.base.BoreStore`, opened by ``storage.open_store`` for an ``s3://`` location).

Same datasets, schemas and partition layout as the folder store (``storage.store``), written with
pyarrow's S3 filesystem; DuckDB reads them as registered pyarrow datasets (the views are the same
SQL). DuckDB's own httpfs extension is NOT used: it is downloaded from the internet on first use
(blocked where this was built) and the PyPI build of it (``duckdb-extension-httpfs``) is made for an
older DuckDB than the one installed here.

Layout under ``s3://bucket/prefix/``::

    runs/launcher_id=L01/shot_count=600/run_id=L01-000600-a/v=<version>/<dataset>.parquet, config.json, ...
    _current/run_id=L01-000600-a/<version>.json      (pointer: which version is current; or a deletion)

``<version>`` is ``<UTC nanoseconds, 20 digits>-<random hex>``; for each run the pointer with the
largest version wins. What is atomic here, and what is not:

* Writing a run puts every object under a fresh ``v=<version>/`` prefix first, then ONE pointer
  object. A reader lists ``_current/`` once and sees either the old version or the new one, never
  a half-written run (S3 PUTs are atomic per object and LIST is strongly consistent on AWS S3 and
  MinIO). Older versions and their pointers are deleted after the switch.
* A crash before the pointer leaves only unreferenced objects under a new ``v=`` prefix, invisible
  to readers and removed by ``vacuum()``.
* A version replaced (or deleted) stays, with its pointer, :attr:`ObjectStore.grace_s` seconds (15
  minutes) after the pointer that superseded it, for readers that listed the pointers before the
  switch (a query, or ``with store.snapshot():``); the next write of the run or ``vacuum()`` removes
  it after that.
* Two writers of DIFFERENT runs never touch the same object. Two writers of the SAME run at once:
  the later version (by the writers' clocks) wins; both write complete versions, so the store stays
  consistent, but which one wins depends on clock skew. The deployment serialises store writes with
  the Dagster pool ``bore_store``; there is no cross-host lock on S3 itself.
* Pointer keys name the run by ``storage.ids.encode_id``; the pointer's content holds the exact ids
  (pointers of the older, lossy encoding are read alike: their content is what counts). A run_id is
  one run in the whole store: ``write_run`` refuses one stored under another launcher unless
  ``allow_move`` (checked against the pointers listed just before; there is no lock on S3).
* Inside ``snapshot()`` the fleet tables are read once, at the first query, and kept with the snapshot.
"""
from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass
from typing import Iterable, Optional
from urllib.parse import urlparse

import pyarrow as pa
import pyarrow.fs as pafs

from analytics.errors import StoreError

from .base import BoreStore, RunEntry, StoreState, check_move, fleet_key
from .ids import encode_id
from .fleet import FLEET_SCHEMAS
from .tables import DATASETS, SCHEMAS

__all__ = ["ObjectStore", "s3_filesystem"]


def s3_filesystem(endpoint: Optional[str] = None, *, region: str = "us-east-1") -> pafs.S3FileSystem:
    """pyarrow's S3 client. ``endpoint``, e.g. ``http://minio:9000``, for S3-compatible servers (None:
    AWS itself); credentials from the AWS SDK's usual sources (``AWS_ACCESS_KEY_ID``,
    ``AWS_SECRET_ACCESS_KEY``, read by the SDK, not here). Settings such as ``$BORE_S3_ENDPOINT`` are
    read by the caller (pipelines/settings.py) and passed in."""
    kwargs: dict = {"allow_bucket_creation": True, "region": region, "connect_timeout": 10, "request_timeout": 60}
    if endpoint:
        u = urlparse(endpoint if "://" in endpoint else f"http://{endpoint}")
        if not u.hostname:
            raise StoreError(f"expected a URL like http://host:9000, got {endpoint!r}", field="BORE_S3_ENDPOINT")
        kwargs.update(endpoint_override=u.netloc, scheme=u.scheme or "http", force_virtual_addressing=False)
    return pafs.S3FileSystem(**kwargs)


def _version() -> str:
    return f"{time.time_ns():020d}-{uuid.uuid4().hex[:12]}"


@dataclass(frozen=True)
class _Pointer:
    run_id: str
    version: str
    key: str           # the pointer object
    path: Optional[str]  # the version's folder (None: the run was deleted)
    launcher_id: Optional[str]
    shot_count: Optional[int]


class ObjectStore(BoreStore):
    """A store at ``s3://bucket/prefix`` (see the module docstring). ``endpoint`` and ``region`` go to
    :func:`s3_filesystem` unless a ``filesystem`` is given."""

    grace_s: float = 900.0

    def __init__(self, url: str, *, endpoint: Optional[str] = None, region: str = "us-east-1",
                 filesystem: Optional[pafs.FileSystem] = None, grace_s: Optional[float] = None):
        if grace_s is not None:
            self.grace_s = float(grace_s)
        u = urlparse(url)
        if u.scheme != "s3" or not u.netloc:
            raise StoreError(f"expected a store URL like s3://bucket/prefix, got {url!r}", field="store")
        self.url = url.rstrip("/")
        self.bucket = u.netloc
        self.base = f"{u.netloc}/{u.path.strip('/')}".rstrip("/")
        self.root = self.url  # what users see as the store's location
        self.fs = filesystem or s3_filesystem(endpoint, region=region)
        try:
            info = self.fs.get_file_info(self.bucket)
            if info.type == pafs.FileType.NotFound:
                self.fs.create_dir(self.bucket)
        except OSError as exc:
            raise StoreError(f"cannot reach the object store: {str(exc).splitlines()[0]}", file=self.url) from None

    # ------------------------------------------------------------------ objects
    def _location(self, key: str) -> str:
        return f"{self.base}/{key}"

    def _exists(self, location) -> bool:
        return self.fs.get_file_info(location).type == pafs.FileType.File

    def _open(self, location):
        return self.fs.open_input_file(location)

    def _put(self, location, data: bytes) -> None:
        with self.fs.open_output_stream(location) as fh:
            fh.write(data)

    def _delete_dir(self, folder: str) -> None:
        try:
            self.fs.delete_dir(folder)
        except (OSError, FileNotFoundError):
            pass

    # ------------------------------------------------------------------ pointers
    def _pointer_key(self, run_id: str, version: str) -> str:
        return self._location(f"_current/run_id={encode_id(run_id)}/{version}.json")

    def _pointers(self) -> dict[str, list[_Pointer]]:
        """Every pointer object, by run id, newest version first (one LIST, then a GET per pointer)."""
        sel = pafs.FileSelector(self._location("_current"), recursive=True, allow_not_found=True)
        out: dict[str, list[_Pointer]] = {}
        for info in self.fs.get_file_info(sel):
            if info.type != pafs.FileType.File or not info.path.endswith(".json"):
                continue
            parent, name = info.path.rsplit("/", 1)
            run_id = parent.rsplit("/", 1)[1].removeprefix("run_id=")
            with self.fs.open_input_stream(info.path) as fh:
                doc = json.loads(fh.read())
            out.setdefault(doc.get("run_id", run_id), []).append(
                _Pointer(doc.get("run_id", run_id), name[:-5], info.path, doc.get("path"), doc.get("launcher_id"),
                         doc.get("shot_count")))
        for v in out.values():
            v.sort(key=lambda p: p.version, reverse=True)
        return out

    def _current(self) -> dict[str, _Pointer]:
        return {rid: ps[0] for rid, ps in self._pointers().items() if ps[0].path}

    def _state(self) -> StoreState:
        """The current pointers (one LIST); the fleet objects are read when first needed and kept."""
        current = self._current()
        runs = {rid: RunEntry(p.launcher_id, p.shot_count, p.path) for rid, p in current.items()}
        fleet = {name: self._location(fleet_key(name)) for name in FLEET_SCHEMAS}
        return StoreState(tuple(sorted((rid, p.version) for rid, p in current.items())), runs, fleet)

    def _fleet_table(self, name: str, state: StoreState) -> pa.Table:
        if name not in state.cache:
            table = self._read_fleet(name, state)
            state.cache[name] = table if table is not None else FLEET_SCHEMAS[name].empty_table()
        return state.cache[name]

    def _expired(self, pointers: list[_Pointer]) -> list[_Pointer]:
        """The older pointers of one run (newest first) superseded more than ``grace_s`` ago."""
        cutoff = time.time_ns() - int(self.grace_s * 1e9)
        return [old for newer, old in zip(pointers, pointers[1:]) if int(newer.version[:20]) < cutoff]

    def _drop(self, pointers: list[_Pointer]) -> None:
        for p in pointers:
            if p.path:
                self._delete_dir(p.path)
            try:
                self.fs.delete_file(p.key)
            except (OSError, FileNotFoundError):
                pass

    # ------------------------------------------------------------------ writes
    def _write_run(self, run_id: str, launcher_id: str, shot_count: int,
                   objects: Iterable[tuple[str, bytes]], allow_move: bool) -> str:
        """Write one run under a fresh version, switch its pointer, then delete the versions
        superseded more than ``grace_s`` ago."""
        before = self._pointers().get(run_id, [])
        check_move(before[0].launcher_id if before and before[0].path else None, run_id, launcher_id, allow_move)
        version = _version()
        folder = f"{self.run_path(launcher_id, shot_count, run_id)}/v={version}"
        try:
            for name, data in objects:
                self._put(f"{folder}/{name}", data)
            self._put(self._pointer_key(run_id, version), json.dumps(
                {"run_id": run_id, "path": folder, "launcher_id": launcher_id, "shot_count": int(shot_count)}).encode())
        except OSError as exc:
            self._delete_dir(folder)
            raise StoreError(f"writing run {run_id} failed: {str(exc).splitlines()[0]}", file=self.url) from None
        self._drop(self._expired([_Pointer(run_id, version, "", folder, launcher_id, shot_count)] + before))
        return f"s3://{folder}"

    def delete_run(self, run_id: str) -> bool:
        """Remove a run: a deletion pointer first (readers stop seeing it), then its objects."""
        old = self._pointers().get(run_id, [])
        present = bool(old and old[0].path)
        if present:
            version = _version()
            self._put(self._pointer_key(run_id, version), json.dumps({"run_id": run_id, "path": None}).encode())
            self._drop(self._expired([_Pointer(run_id, version, "", None, None, None)] + old))
        return present

    def vacuum(self) -> int:
        """Delete versions superseded more than ``grace_s`` ago and leftovers of writes that crashed
        before their pointer (only those older than one hour, so a write in progress is never
        touched). Returns the number of version folders removed."""
        ptrs = self._pointers()
        for ps in ptrs.values():
            self._drop(self._expired(ps))
        ptrs = self._pointers()
        keep = {p.path for ps in ptrs.values() for p in ps if p.path}
        cutoff = time.time_ns() - 3600 * 10**9
        removed = 0
        sel = pafs.FileSelector(self._location("runs"), recursive=True, allow_not_found=True)
        for info in self.fs.get_file_info(sel):
            last = info.path.rsplit("/", 1)[-1]
            if info.type == pafs.FileType.Directory and last.startswith("v=") and info.path not in keep:
                if int(last[2:22]) < cutoff:
                    self._delete_dir(info.path)
                    removed += 1
        return removed

    # ------------------------------------------------------------------ views
    def _view_sources(self, con, state: StoreState) -> dict[str, str]:
        """pyarrow datasets of the current version of every run, and the fleet tables, registered on
        ``con`` (DuckDB pushes projections and filters down into the dataset scans)."""
        import pyarrow.dataset as ds

        out = {}
        for name in DATASETS:
            files = [f"{e.location}/{name}.parquet" for e in state.runs.values()]
            dset = ds.dataset(files, schema=SCHEMAS[name], format="parquet", filesystem=self.fs) if files \
                else ds.dataset(SCHEMAS[name].empty_table())
            con.register(f"_ds_{name}", dset)
            out[name] = f"_ds_{name}"
        for name in FLEET_SCHEMAS:
            con.register(f"_fleet_{name}", self._fleet_table(name, state))
            out[name] = f"_fleet_{name}"
        return out
