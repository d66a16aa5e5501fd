"""Opening a store by its location: a folder, or ``s3://bucket/prefix``."""
from __future__ import annotations

import os
from typing import Optional

from .base import BoreStore
from .store import Store

__all__ = ["open_store"]


def open_store(location: str | os.PathLike, *, s3_endpoint: Optional[str] = None,
               s3_region: str = "us-east-1") -> BoreStore:
    """The store at ``location``: ``s3://bucket/prefix`` for S3-compatible object storage
    (``storage.objectstore.ObjectStore``, reached at ``s3_endpoint``, e.g. ``http://minio:9000``),
    anything else a folder (``storage.store.Store``). Where the location comes from (``--store``,
    ``$BORE_STORE``) is the caller's business (pipelines/settings.py)."""
    loc = os.fspath(location)
    if loc.startswith("s3:/") and not loc.startswith("s3://"):  # a URL that went through pathlib.Path
        loc = "s3://" + loc[len("s3:/"):]
    if loc.startswith("s3://"):
        # Imported here on purpose: the S3 store loads pyarrow.fs's S3 client, which a folder store
        # (every CLI call on a local store) never needs.
        from .objectstore import ObjectStore

        return ObjectStore(loc, endpoint=s3_endpoint, region=s3_region)
    return Store(loc)
