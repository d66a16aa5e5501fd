"""The store on S3-compatible object storage (MinIO, AWS S3, moto): ``s3://bucket/prefix`` (a
:class:`storage.base.BoreStore`, opened by ``storage.open_store`` for an ``s3://`` location).

Same layout, datasets, schemas and manifest as the folder store (docs/storage.md)::

    runs/launcher_id=L01/shot_count=600/run_id=L01-000600-a/v=<version>/<dataset>.parquet, config.json, ...
    fleet/launcher_id=L01/v=<version>/<dataset>.parquet, _refresh.bin
    _manifest.json                          THE committed state (storage/manifest.py)
    _leases/launcher_id=L01.json            a launcher's refresh lease (storage/lease.py)

Data objects are written with pyarrow's S3 filesystem under fresh keys and never overwritten; DuckDB
reads them as registered pyarrow datasets (the views are the same SQL). DuckDB's httpfs extension is
NOT used: it is downloaded from the internet on first use (blocked where this was built) and the PyPI
build of it is made for an older DuckDB than the one installed here.

**Commits are a compare-and-swap that S3 performs.** A writer puts its new objects, then replaces
``_manifest.json`` with a PUT conditional on the ETag it read (``If-Match``; the first manifest with
``If-None-Match: *``), through boto3 (storage/s3cas.py: pyarrow cannot send these headers). When
another commit came in between, S3 refuses it (412) and the writer reads the new manifest, replays its
operations on it (storage/manifest.py: the same-run rule and a fleet write's expected version are
checked again, there) and tries again; :attr:`ObjectStore.commits` counts attempts and conflicts.
So two writers never lose each other's work, and a reader's one GET of the manifest is one committed
state whole; every object it names is write-once, so reading it in several ranged requests is safe.

* A crash before the manifest leaves only objects no manifest names, invisible to readers and
  removed by ``vacuum()`` (after an hour, so a write in progress is never touched).
* A version replaced (or deleted) stays :attr:`ObjectStore.grace_s` seconds (15 minutes) after the
  commit that retired it, for readers on an older manifest; the first commit after that deletes it.
* **Stores of the old layout** (per-run pointers ``_current/run_id=<id>/<version>.json``, one
  ``fleet/<dataset>.parquet`` per dataset holding every launcher, no ``_manifest.json``) read as they
  are; the first writer commits them as the first manifest (``If-None-Match: *``: one writer does)
  and splits the fleet files by launcher. Writers of the old version must be stopped first: what
  they write after that is not in the manifest (``vacuum`` keeps every version a pointer names).
"""
from __future__ import annotations

import json
import random
import time
from contextlib import contextmanager
from typing import Iterator, Optional
from urllib.parse import urlparse

import pyarrow.fs as pafs

from analytics.errors import StoreError

from .base import BoreStore, FleetEntry, RunEntry, StoreState
from .fleet import FLEET_SCHEMAS
from .ids import encode_id
from .lease import ObjectLease
from .manifest import LEGACY_FLEET, Changes, Manifest
from .s3cas import NOT_MODIFIED, Conflict, S3Objects
from .tables import SCHEMAS

__all__ = ["ObjectStore", "s3_filesystem"]

MANIFEST_KEY = "_manifest.json"


def s3_filesystem(endpoint: Optional[str] = None, *, region: str = "us-east-1") -> pafs.S3FileSystem:
    """pyarrow's S3 client. ``endpoint``, e.g. ``http://minio:9000``, for S3-compatible servers (None:
    AWS itself); credentials from the AWS SDK's usual sources (``AWS_ACCESS_KEY_ID``,
    ``AWS_SECRET_ACCESS_KEY``, read by the SDK, not here). Settings such as ``$BORE_S3_ENDPOINT`` are
    read by the caller (pipelines/settings.py) and passed in."""
    kwargs: dict = {"allow_bucket_creation": True, "region": region, "connect_timeout": 10, "request_timeout": 60}
    if endpoint:
        kwargs.update(endpoint_override=_netloc(endpoint), scheme=urlparse(_url(endpoint)).scheme or "http",
                      force_virtual_addressing=False)
    return pafs.S3FileSystem(**kwargs)


def _url(endpoint: str) -> str:
    return endpoint if "://" in endpoint else f"http://{endpoint}"


def _netloc(endpoint: str) -> str:
    u = urlparse(_url(endpoint))
    if not u.hostname:
        raise StoreError(f"expected a URL like http://host:9000, got {endpoint!r}", field="BORE_S3_ENDPOINT")
    return u.netloc


class ObjectStore(BoreStore):
    """A store at ``s3://bucket/prefix`` (see the module docstring). ``endpoint`` and ``region`` go to
    :func:`s3_filesystem` and the conditional-request client unless a ``filesystem`` is given."""

    #: A refresh lease's time to live (s); its holder renews it every third of that.
    lease_ttl_s: float = 60.0
    #: Give up a commit after this many lost compare-and-swaps in a row.
    max_commit_attempts: int = 200

    def __init__(self, url: str, *, endpoint: Optional[str] = None, region: str = "us-east-1",
                 filesystem: Optional[pafs.FileSystem] = None, grace_s: Optional[float] = None):
        if grace_s is not None:
            self.grace_s = float(grace_s)
        u = urlparse(url)
        if u.scheme != "s3" or not u.netloc:
            raise StoreError(f"expected a store URL like s3://bucket/prefix, got {url!r}", field="store")
        if endpoint:
            _netloc(endpoint)
        self.url = url.rstrip("/")
        self.bucket = u.netloc
        self.prefix = u.path.strip("/")
        self.base = f"{u.netloc}/{self.prefix}".rstrip("/")
        self.root = self.url  # what users see as the store's location
        self.fs = filesystem or s3_filesystem(endpoint, region=region)
        self.objects = S3Objects(self.bucket, _url(endpoint) if endpoint else None, region)
        self.commits = {"attempts": 0, "conflicts": 0, "committed": 0}
        self._last: tuple[str, StoreState] | None = None
        try:
            info = self.fs.get_file_info(self.bucket)
            if info.type == pafs.FileType.NotFound:
                self.fs.create_dir(self.bucket)
        except OSError as exc:
            raise StoreError(f"cannot reach the object store: {str(exc).splitlines()[0]}", file=self.url) from None

    # ------------------------------------------------------------------ objects
    def _key(self, rel: str) -> str:
        """The S3 key (within the bucket) of ``rel``."""
        return f"{self.prefix}/{rel}" if self.prefix else rel

    def _location(self, key: str) -> str:
        return f"{self.base}/{key}"

    def _public(self, location) -> str:
        return f"s3://{location}"

    def _exists(self, location) -> bool:
        return self.fs.get_file_info(location).type == pafs.FileType.File

    def _open(self, location):
        return self.fs.open_input_file(location)

    def _filesystem(self):
        return self.fs

    def _put(self, location, data: bytes) -> None:
        try:
            with self.fs.open_output_stream(location) as fh:
                fh.write(data)
        except OSError as exc:
            raise StoreError(f"writing failed: {str(exc).splitlines()[0]}", file=f"s3://{location}") from None

    def _remove(self, rel: str) -> None:
        """Delete a version folder (``.../v=...`` or an old layout's run folder) or one object."""
        if rel.rsplit("/", 1)[-1].startswith(("v=", "run_id=")):
            self.objects.delete_prefix(self._key(rel))
        else:
            self.objects.delete(self._key(rel))

    # ------------------------------------------------------------------ the committed state
    def _manifest(self) -> tuple[Manifest, Optional[str]]:
        """The latest manifest and its ETag (no ``_manifest.json`` yet: the old layout's, and None)."""
        got = self.objects.get(self._key(MANIFEST_KEY))
        if got is None:
            return self._legacy_manifest(), None
        raw, etag = got
        return Manifest.loads(raw, f"{self.url}/{MANIFEST_KEY}"), etag

    def _to_state(self, man: Manifest) -> StoreState:
        runs = {rid: RunEntry(r["launcher_id"], int(r["shot_count"]), self._location(r["path"]),
                              tuple(r["files"]) if r.get("files") is not None else None)
                for rid, r in man.runs.items()}
        fleet = {lid: FleetEntry(e["version"], {n: self._location(p) for n, p in e["files"].items()})
                 for lid, e in man.fleet.items()}
        return StoreState(man.commit, runs, fleet)

    def _state(self) -> StoreState:
        """One GET of the manifest (a 304 when it is the one already read)."""
        last = self._last
        got = self.objects.get(self._key(MANIFEST_KEY), if_none_match=last[0] if last else None)
        if got is NOT_MODIFIED:
            return last[1]
        if got is None:
            return self._to_state(self._legacy_manifest())
        raw, etag = got
        state = self._to_state(Manifest.loads(raw, f"{self.url}/{MANIFEST_KEY}"))
        self._last = (etag, state)
        return state

    def _legacy_manifest(self) -> Manifest:
        """The old layout's state: the newest pointer of each run (one LIST, a GET per pointer) and
        the fleet files ``fleet/<dataset>.parquet`` (every launcher in each)."""
        newest: dict[str, tuple[str, dict]] = {}
        for rid, name, doc in self._pointers():
            if rid not in newest or name > newest[rid][0]:
                newest[rid] = (name, doc)
        files_of: dict[str, list[str]] = {}  # one LIST of runs/: each version folder's files
        sel = pafs.FileSelector(self._location("runs"), recursive=True, allow_not_found=True)
        for info in self.fs.get_file_info(sel):
            if info.type == pafs.FileType.File:
                folder, _, name = info.path.removeprefix(f"{self.base}/").rpartition("/")
                files_of.setdefault(folder, []).append(name)
        runs = {}
        for rid, (_, d) in newest.items():
            if d.get("path"):
                rel = d["path"].removeprefix(f"{self.base}/")
                runs[rid] = {"launcher_id": d["launcher_id"], "shot_count": int(d["shot_count"]), "path": rel,
                             "files": sorted(files_of.get(rel, []))}
        files = {n: f"fleet/{n}.parquet" for n in FLEET_SCHEMAS if self._exists(self._location(f"fleet/{n}.parquet"))}
        fleet = {LEGACY_FLEET: {"version": "legacy", "files": files}} if files else {}
        token = "legacy-" + ",".join(sorted(f"{rid}@{n}" for rid, (n, _) in newest.items()))
        return Manifest(0, token, runs, fleet, [])

    def _pointers(self) -> Iterator[tuple[str, str, dict]]:
        """Every pointer object of the old layout: (run id, pointer name, its content)."""
        sel = pafs.FileSelector(self._location("_current"), recursive=True, allow_not_found=True)
        for info in self.fs.get_file_info(sel):
            if info.type != pafs.FileType.File or not info.path.endswith(".json"):
                continue
            parent, name = info.path.rsplit("/", 1)
            with self.fs.open_input_stream(info.path) as fh:
                doc = json.loads(fh.read())
            yield doc.get("run_id", parent.rsplit("/", 1)[1].removeprefix("run_id=")), name, doc

    # ------------------------------------------------------------------ transactions
    @contextmanager
    def _transaction(self) -> Iterator[Changes]:
        txn = Changes()
        try:
            yield txn
            if txn.changed:
                self._commit(txn)
        except BaseException:
            for key in txn.staged:
                self.objects.delete(self._key(key))
            raise

    def _stage(self, txn: Changes, key: str, data: bytes) -> None:
        txn.staged.append(key)
        self._put(self._location(key), data)

    def _commit(self, txn: Changes) -> Manifest:
        """Replay ``txn`` on the latest manifest and put it conditionally, until one put wins."""
        for attempt in range(1, self.max_commit_attempts + 1):
            base, etag = self._manifest()
            self._split_legacy_fleet(txn, base)
            new, expired = txn.apply(base, self.grace_s)  # a refusal propagates: the staged objects go
            self.commits["attempts"] += 1
            try:
                self.objects.put(self._key(MANIFEST_KEY), new.dumps(), if_match=etag, if_absent=etag is None)
                break
            except Conflict:
                self.commits["conflicts"] += 1
                if self._manifest()[0].commit == new.commit:  # our PUT did land (a retried request)
                    break
                time.sleep(random.uniform(0, min(0.5, 0.01 * 2 ** min(attempt, 6))))
            except StoreError as exc:  # no answer: did it land? (then the staged objects are named)
                try:
                    landed = self._manifest()[0].commit == new.commit
                except StoreError:
                    txn.staged.clear()  # unknown: keep them (vacuum removes them if unnamed)
                    raise StoreError(f"commit outcome unknown ({exc.message}); run the write again",
                                     file=self.url) from None
                if not landed:
                    raise
                break
        else:
            raise StoreError(f"commit failed: {self.max_commit_attempts} other commits came first", file=self.url)
        self.commits["committed"] += 1
        live = new.referenced()
        for op in txn.ops:  # a split another writer did first: ours is not named
            if getattr(op, "applied", True) is False:
                for path in (p for files in op.entries.values() for p in files.values()):
                    if path not in live:
                        self.objects.delete(self._key(path))
        for rel in expired:
            self._remove(rel)
        return new

    def refresh_lease(self, launcher_id: str, wait_s: float):
        @contextmanager
        def held():
            lease = ObjectLease(self.objects, self._key(f"_leases/launcher_id={encode_id(launcher_id)}.json"),
                                launcher_id, self.lease_ttl_s)
            got = lease.acquire(wait_s)
            try:
                yield got
            finally:
                lease.release(got)
        return held()

    def vacuum(self) -> int:
        """Commit the manifest (the old layout's first one, or without the retired versions whose
        grace period is over, deleting those), then delete objects no manifest names that are older
        than one hour (so a write in progress is never touched). Returns how many were removed."""
        with self._transaction() as txn:
            txn.force = True
        keep = self._manifest()[0].referenced()
        keep |= {d["path"].removeprefix(f"{self.base}/") for _, _, d in self._pointers() if d.get("path")}
        cutoff = time.time_ns() - 3600 * 10**9
        stray: set[str] = set()
        for top in ("runs", "fleet"):
            sel = pafs.FileSelector(self._location(top), recursive=True, allow_not_found=True)
            for info in self.fs.get_file_info(sel):
                rel = info.path.removeprefix(f"{self.base}/")
                parts = rel.split("/")
                at = next((i for i, p in enumerate(parts) if p.startswith("v=")), None)
                if info.type != pafs.FileType.File or at is None or not parts[at][2:22].isdigit():
                    continue
                folder = "/".join(parts[:at + 1])
                if rel not in keep and folder not in keep and int(parts[at][2:22]) < cutoff:
                    stray.add(folder if top == "runs" else rel)
        for rel in sorted(stray):
            self._remove(rel)
        return len(stray)

    # ------------------------------------------------------------------ views
    def _view_sources(self, con, state: StoreState) -> dict[str, str]:
        """pyarrow datasets of the current files of every dataset, registered on ``con`` (DuckDB
        pushes projections and filters down into the dataset scans)."""
        import pyarrow.dataset as ds

        out = {}
        schemas = {**SCHEMAS, **FLEET_SCHEMAS}
        for name, files in self._dataset_files(state).items():
            dset = ds.dataset(files, schema=schemas[name], format="parquet", filesystem=self.fs) if files \
                else ds.dataset(schemas[name].empty_table())
            con.register(f"_ds_{name}", dset)
            out[name] = f"_ds_{name}"
        return out
