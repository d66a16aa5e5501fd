"""Small helpers the tests share (the accuracy ones, pose errors and padding, live in the package:
``analytics.metrics``, ``SimulatedRun.padded`` and ``pipelines.bench.targets.ACCEPTANCE``)."""
from __future__ import annotations

import contextlib

import hashlib
import tempfile
from pathlib import Path

from pipelines import service
from pipelines.config import PipelineConfig
from storage.catalog import Catalog


def catalog_for(store) -> Catalog:
    """SQLite in the store folder; for an object store, SQLite in a temporary folder."""
    root = str(store.root)
    if root.startswith("s3://"):
        return Catalog("sqlite:///" + str(Path(tempfile.mkdtemp(prefix="bore-cat-")) / "catalog.sqlite"))
    return Catalog(store_root=store.root)


def ingest(path, store, *, catalog: Catalog | None = None, config: PipelineConfig = PipelineConfig(),
           limits=None, refresh: bool = True, front_end: str = "cli") -> service.RunReport:
    """One run through the service, as ``bore ingest`` does it (refresh and alert sync included)."""
    batch = service.ingest_runs([path], store, catalog or catalog_for(store), config, limits,
                                front_end=front_end, refresh=refresh)
    [report] = batch.runs
    return report


def ingest_ok(path, store, **kw) -> service.RunReport:
    """``ingest``, asserting that the run was stored."""
    report = ingest(path, store, **kw)
    assert report.ok, f"{path}: {report.reason}"
    return report


def store_tree(root) -> dict[str, str]:
    """Every file of a folder store (not the catalog kept beside it, not the lock) and a hash of its
    bytes: equal before and after means the store is byte-for-byte unchanged."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock" and not p.name.startswith("catalog.")}


def scale_profile(k: float):
    """An edit of a profile.json document (for broken-input tests): every coordinate and radius times ``k``."""
    def fn(doc):
        for s in doc["segments"]:
            for key in ("center", "start", "end"):
                if key in s:
                    s[key] = [k * v for v in s[key]]
            if "radius" in s:
                s["radius"] *= k
    return fn


@contextlib.contextmanager
def moto_server():
    """A loopback S3 server (moto) on a free port, until the block ends; yields its endpoint URL."""
    import socket
    import time

    from moto.server import ThreadedMotoServer

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    try:
        deadline = time.time() + 20
        while time.time() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.1)
        yield f"http://127.0.0.1:{port}"
    finally:
        server.stop()
