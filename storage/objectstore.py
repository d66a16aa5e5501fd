"""The store on S3-compatible object storage (MinIO, AWS S3, moto): ``s3://bucket/prefix``.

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
  to readers and removed by ``vacuum()``. A crash after it leaves an older version that the next
  write of the run (or ``vacuum()``) removes.
* Two writers of DIFFERENT runs never touch the same object. Two writers of the SAME run at once:
  the later version (by the writers' clocks) wins; both write complete versions, so the store stays
  consistent, but which one wins depends on clock skew. The deployment serialises store writes with
  the Dagster pool ``bore_store``; there is no cross-host lock on S3 itself.
* A reader that started a query before a replacement may fail on a deleted old object (it does
  not read mixed data); retrying the query reads the new version.
"""
from __future__ import annotations

import io
import json
import os
import time
import uuid
from dataclasses import dataclass
from typing import Optional
from urllib.parse import urlparse

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from analytics.errors import StoreError
from sensors.runformat import path_component

from .tables import DATASETS, SCHEMAS


def s3_filesystem(endpoint: Optional[str] = None) -> pafs.S3FileSystem:
    """pyarrow's S3 client. ``endpoint`` (else ``$BORE_S3_ENDPOINT``), e.g. ``http://minio:9000``, for
    S3-compatible servers; credentials and region from the usual AWS variables
    (``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_REGION``)."""
    endpoint = endpoint if endpoint is not None else os.environ.get("BORE_S3_ENDPOINT")
    kwargs: dict = {"allow_bucket_creation": True,
                    "region": os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or "us-east-1",
                    "connect_timeout": 10, "request_timeout": 60}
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


class ObjectStore:
    """A store at ``s3://bucket/prefix`` (see the module docstring). Same methods as ``Store``."""

    def __init__(self, url: str, filesystem: Optional[pafs.FileSystem] = None):
        u = urlparse(url)
        if u.scheme != "s3" or not u.netloc:
            raise StoreError(f"expected a store URL like s3://bucket/prefix, got {url!r}", field="store")
        self.url = url.rstrip("/")
        self.bucket = u.netloc
        self.base = f"{u.netloc}/{u.path.strip('/')}".rstrip("/")
        self.root = self.url  # what users see as the store's location
        self.fs = filesystem or s3_filesystem()
        try:
            info = self.fs.get_file_info(self.bucket)
            if info.type == pafs.FileType.NotFound:
                self.fs.create_dir(self.bucket)
        except OSError as exc:
            raise StoreError(f"cannot reach the object store: {str(exc).splitlines()[0]}", file=self.url) from None

    # ------------------------------------------------------------------ pointers
    def _pointers(self) -> dict[str, list[_Pointer]]:
        """Every pointer object, by run id, newest version first (one LIST, then a GET per pointer)."""
        sel = pafs.FileSelector(f"{self.base}/_current", recursive=True, allow_not_found=True)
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

    def run_paths(self, run_id: str) -> list[str]:
        cur = self._current().get(run_id)
        return [cur.path] if cur else []

    def run_path(self, launcher_id: str, shot_count: int, run_id: str) -> str:
        return (f"{self.base}/runs/launcher_id={path_component(launcher_id)}/shot_count={int(shot_count)}"
                f"/run_id={path_component(run_id)}")

    # ------------------------------------------------------------------ writes
    def _put(self, key: str, data: bytes) -> None:
        with self.fs.open_output_stream(key) as fh:
            fh.write(data)

    def write_run(self, run_id: str, launcher_id: str, shot_count: int, tables: dict[str, pa.Table],
                  files: dict[str, bytes]) -> str:
        """Write one run under a fresh version, switch its pointer, then delete older versions."""
        missing = set(DATASETS) - set(tables)
        if missing:
            raise StoreError(f"tables missing for run {run_id}: {sorted(missing)}")
        version = _version()
        folder = f"{self.run_path(launcher_id, shot_count, run_id)}/v={version}"
        try:
            for name, table in tables.items():
                buf = io.BytesIO()
                pq.write_table(table, buf, compression="zstd")
                self._put(f"{folder}/{name}.parquet", buf.getvalue())
            for name, data in files.items():
                self._put(f"{folder}/{name}", data)
            old = self._pointers().get(run_id, [])
            self._put(f"{self.base}/_current/run_id={path_component(run_id)}/{version}.json", json.dumps(
                {"run_id": run_id, "path": folder, "launcher_id": launcher_id, "shot_count": int(shot_count)}).encode())
        except OSError as exc:
            self._delete_dir(folder)
            raise StoreError(f"writing run {run_id} failed: {str(exc).splitlines()[0]}", file=self.url) from None
        self._drop(old)
        return f"s3://{folder}"

    def delete_run(self, run_id: str) -> bool:
        """Remove a run: a deletion pointer first (readers stop seeing it), then its objects."""
        old = self._pointers().get(run_id, [])
        present = bool(old and old[0].path)
        if old:
            self._put(f"{self.base}/_current/run_id={path_component(run_id)}/{_version()}.json",
                      json.dumps({"run_id": run_id, "path": None}).encode())
            self._drop(old)
        return present

    def _delete_dir(self, folder: str) -> None:
        try:
            self.fs.delete_dir(folder)
        except (OSError, FileNotFoundError):
            pass

    def _drop(self, pointers: list[_Pointer]) -> None:
        for p in pointers:
            if p.path:
                self._delete_dir(p.path)
            try:
                self.fs.delete_file(p.key)
            except (OSError, FileNotFoundError):
                pass

    def vacuum(self) -> int:
        """Delete what no pointer references: versions older than the current one and leftovers of
        writes that crashed before their pointer (only those older than one hour, so a write in
        progress is never touched). Returns the number of version folders removed."""
        ptrs = self._pointers()
        keep = {ps[0].path for ps in ptrs.values() if ps[0].path}
        for ps in ptrs.values():
            self._drop(ps[1:])
        cutoff = time.time_ns() - 3600 * 10**9
        removed = 0
        sel = pafs.FileSelector(f"{self.base}/runs", recursive=True, allow_not_found=True)
        for info in self.fs.get_file_info(sel):
            last = info.path.rsplit("/", 1)[-1]
            if info.type == pafs.FileType.Directory and last.startswith("v=") and info.path not in keep:
                if int(last[2:22]) < cutoff:
                    self._delete_dir(info.path)
                    removed += 1
        return removed

    def read_run_table(self, run_id: str, name: str, columns: list[str] | None = None) -> pa.Table:
        """One dataset of a stored run (its current version)."""
        import pyarrow.parquet as pq

        paths = self.run_paths(run_id)
        if not paths:
            raise StoreError(f"run {run_id!r} is not in the store", file=self.url)
        with self.fs.open_input_file(f"{paths[0]}/{name}.parquet") as fh:
            return pq.read_table(fh, columns=columns)

    def read_run_bytes(self, run_id: str, name: str) -> bytes:
        """One file of a stored run (its current version)."""
        paths = self.run_paths(run_id)
        if not paths:
            raise StoreError(f"run {run_id!r} is not in the store", file=self.url)
        with self.fs.open_input_stream(f"{paths[0]}/{name}") as fh:
            return fh.read()

    # ------------------------------------------------------------------ fleet datasets (issue 5)
    def _fleet_key(self, name: str) -> str:
        return f"{self.base}/fleet/{name}.parquet"

    def _read_fleet(self, name: str) -> pa.Table | None:
        import pyarrow.parquet as pq

        from .fleet import FLEET_SCHEMAS

        key = self._fleet_key(name)
        if self.fs.get_file_info(key).type != pafs.FileType.File:
            return None
        with self.fs.open_input_file(key) as fh:
            return pq.read_table(fh).cast(FLEET_SCHEMAS[name])

    def write_fleet(self, tables: dict[str, pa.Table], launcher_id: str | None = None) -> None:
        """Replace ``launcher_id``'s rows (or all rows) of the fleet datasets: one object per dataset,
        rewritten whole (an S3 PUT is atomic per object). Unlike the folder store there is no lock:
        one fleet refresh at a time per store (the Dagster fleet job is a single run)."""
        import pyarrow.compute as pc
        import pyarrow.parquet as pq

        from .fleet import FLEET_SCHEMAS

        for name, table in tables.items():
            schema = FLEET_SCHEMAS[name]
            table = table.select(schema.names).cast(schema)
            old = self._read_fleet(name) if launcher_id is not None else None
            if old is not None:
                table = pa.concat_tables([old.filter(pc.not_equal(old["launcher_id"], launcher_id)), table])
            buf = pa.BufferOutputStream()
            pq.write_table(table, buf, compression="zstd")
            self._put(self._fleet_key(name), buf.getvalue().to_pybytes())

    # ------------------------------------------------------------------ views
    def connect(self):
        """An in-memory DuckDB connection with the store's views, over pyarrow datasets of the current
        version of every run (DuckDB pushes projections and filters down into the scan)."""
        import duckdb
        import pyarrow.dataset as ds

        from .store import VIEW_SQL

        current = self._current()
        con = duckdb.connect(":memory:")
        for name in DATASETS:
            files = [f"{p.path}/{name}.parquet" for p in current.values()]
            dset = ds.dataset(files, schema=SCHEMAS[name], format="parquet", filesystem=self.fs) if files \
                else ds.dataset(SCHEMAS[name].empty_table())
            con.register(f"_ds_{name}", dset)
            cols = ", ".join(f'"{f.name}"' for f in SCHEMAS[name])
            con.execute(f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM _ds_{name}")
        from .fleet import FLEET_SCHEMAS

        for name, schema in FLEET_SCHEMAS.items():
            table = self._read_fleet(name)
            con.register(f"_fleet_{name}", table if table is not None else schema.empty_table())
            cols = ", ".join(f'"{f.name}"' for f in schema)
            con.execute(f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM _fleet_{name}")
        for name, sql in VIEW_SQL.items():
            con.execute(f"CREATE OR REPLACE VIEW {name} AS {sql}")
        return con

    def query(self, sql: str) -> pa.Table:
        import duckdb

        con = self.connect()
        try:
            rel = con.sql(sql)
            if rel is None:
                return pa.table({})
            fetch = getattr(rel, "to_arrow_table", None) or rel.arrow
            return fetch()
        except duckdb.Error as exc:
            raise StoreError(f"query failed: {str(exc).splitlines()[0]}") from None
        finally:
            con.close()
