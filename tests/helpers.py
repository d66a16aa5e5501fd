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


class _AtomicConditionalWrites:
    """WSGI middleware for moto: one conditional write (``If-Match`` / ``If-None-Match``) at a time.

    moto 5.2.7 checks a PUT's condition and then stores the object in two steps without a lock
    (``moto/s3/responses.py``, ``put_object``), so two conditional PUTs in two server threads could
    both pass; AWS S3 and MinIO decide them atomically. Serialising them gives the loopback server
    S3's guarantee (every write of the store's manifest and leases is conditional). Reads and plain
    writes stay concurrent."""

    def __init__(self, app):
        import threading

        self.app, self.lock = app, threading.Lock()

    def __call__(self, environ, start_response):
        conditional = environ.get("REQUEST_METHOD") in ("PUT", "POST", "DELETE") and (
            "HTTP_IF_MATCH" in environ or "HTTP_IF_NONE_MATCH" in environ)
        if not conditional:
            return self.app(environ, start_response)
        with self.lock:
            return list(self.app(environ, start_response))


@contextlib.contextmanager
def moto_server():
    """A loopback S3 server (moto) on a free port, until the block ends; yields its endpoint URL.
    Conditional writes are atomic, as on S3 (:class:`_AtomicConditionalWrites`); request logs off."""
    import logging
    import threading

    from moto.moto_server.werkzeug_app import DomainDispatcherApplication, MotoRequestHandler, create_backend_app
    from werkzeug.serving import make_server

    logging.getLogger("werkzeug").setLevel(logging.ERROR)
    app = _AtomicConditionalWrites(DomainDispatcherApplication(create_backend_app))
    server = make_server("127.0.0.1", 0, app, threaded=True, request_handler=MotoRequestHandler)
    thread = threading.Thread(target=server.serve_forever, daemon=True, name="moto-server")
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        thread.join()
