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


#: Columns that say where and when a run was stored, not what was measured.
VOLATILE_COLUMNS = frozenset({"source_path", "ingested_at"})


def dataset_table(store, name: str):
    """A dataset of ``store`` as an Arrow table in a canonical row order (every column but the
    volatile ones, sorted on all of them), so two stores' tables compare with ``equals``."""
    cols = [c for c in store.query(f"SELECT * FROM {name} LIMIT 0").column_names if c not in VOLATILE_COLUMNS]
    t = store.query(f"SELECT {', '.join(f'{chr(34)}{c}{chr(34)}' for c in cols)} FROM {name}")
    return t.sort_by([(c, "ascending") for c in cols if not str(t.schema.field(c).type).startswith(("list", "struct"))])


def assert_same_datasets(a, b, names=None, fleet: bool = False) -> None:
    """The datasets of stores ``a`` and ``b`` are equal bit for bit: every per-run dataset (and with
    ``fleet`` every fleet dataset but ``fleet_state``, whose times and owner say when and by whom a
    refresh ran), compared as tables (not as files, whose bytes carry write times), float columns
    by their bits (NaN equal to NaN at the same place, -0.0 not equal to 0.0)."""
    import numpy as np
    import pyarrow as pa

    from storage.views import DATASETS, FLEET_DATASETS

    if names is None:
        names = list(DATASETS) + ([n for n in FLEET_DATASETS if n != "fleet_state"] if fleet else [])
    problems = []
    for name in names:
        ta, tb = dataset_table(a, name), dataset_table(b, name)
        if ta.schema != tb.schema or ta.num_rows != tb.num_rows:
            problems.append(f"{name}: {ta.num_rows} rows {ta.schema.names} against {tb.num_rows} rows {tb.schema.names}")
            continue
        for c in ta.column_names:
            ca, cb = ta[c].combine_chunks(), tb[c].combine_chunks()
            if pa.types.is_floating(ca.type):
                width = {2: np.uint16, 4: np.uint32, 8: np.uint64}[ca.type.byte_width]
                va = ca.fill_null(0).to_numpy(zero_copy_only=False).view(width)
                vb = cb.fill_null(0).to_numpy(zero_copy_only=False).view(width)
                same = ca.is_null().equals(cb.is_null()) and np.array_equal(va, vb)
            else:
                same = ca.equals(cb)
            if not same:
                rows = [i for i in range(len(ca)) if ca[i] != cb[i]][:3] if len(ca) < 200_000 else []
                problems.append(f"{name}.{c}: differs, e.g. rows {rows}: "
                                f"{[ca[i].as_py() for i in rows]} against {[cb[i].as_py() for i in rows]}")
    assert not problems, "datasets differ:\n" + "\n".join(problems)
