"""Compare-and-swap on S3: conditional PUTs of small objects (the store's manifest, the refresh leases),
with boto3 (docs/storage.md).

pyarrow's ``S3FileSystem`` cannot send ``If-None-Match`` / ``If-Match`` (it drops metadata keys it does
not know: tried with pyarrow 26, two "create if absent" writes of one key both succeed), so these few
requests go through boto3, the AWS SDK for Python. AWS S3 (since 2024), MinIO and moto (5.x) answer
them: ``PUT`` with ``If-None-Match: *`` creates a key only if it does not exist, ``PUT`` with
``If-Match: <etag>`` replaces it only if it is still that version; otherwise 412 Precondition Failed
(or 409 ConditionalRequestConflict for two such requests at the same moment), here :class:`Conflict`.
Credentials come from the AWS SDK's usual sources (``AWS_ACCESS_KEY_ID``, ...), read by boto3.
"""
from __future__ import annotations

from typing import Optional

from analytics.errors import StoreError

__all__ = ["Conflict", "NOT_MODIFIED", "S3Objects"]

#: :meth:`S3Objects.get` with ``if_none_match`` of the current ETag: the object has not changed.
NOT_MODIFIED = object()


class Conflict(Exception):
    """A conditional request's condition did not hold: the object changed (or appeared) meanwhile."""


def _code(exc) -> tuple[str, int]:
    err = getattr(exc, "response", {}) or {}
    return str(err.get("Error", {}).get("Code", "")), int(err.get("ResponseMetadata", {}).get("HTTPStatusCode", 0))


class S3Objects:
    """Small objects of one bucket through boto3, with conditions. ``endpoint`` as for the store
    (None: AWS itself)."""

    def __init__(self, bucket: str, endpoint: Optional[str] = None, region: str = "us-east-1"):
        import boto3
        from botocore.config import Config

        self.bucket = bucket
        cfg = Config(retries={"max_attempts": 5, "mode": "standard"}, connect_timeout=10, read_timeout=60,
                     s3={"addressing_style": "path"} if endpoint else {})
        self.client = boto3.session.Session().client("s3", endpoint_url=endpoint, region_name=region, config=cfg)

    def _fail(self, what: str, key: str, exc) -> StoreError:
        return StoreError(f"{what} failed: {str(exc).splitlines()[0]}", file=f"s3://{self.bucket}/{key}")

    def get(self, key: str, if_none_match: Optional[str] = None):
        """(content, etag) of ``key``; None if absent; :data:`NOT_MODIFIED` if its ETag is still
        ``if_none_match``. One GET: the content is one version whole."""
        import botocore.exceptions as bex

        kw = {"IfNoneMatch": if_none_match} if if_none_match else {}
        try:
            r = self.client.get_object(Bucket=self.bucket, Key=key, **kw)
            return r["Body"].read(), r["ETag"]
        except bex.ClientError as exc:
            code, status = _code(exc)
            if status == 304 or code == "304":
                return NOT_MODIFIED
            if code in ("NoSuchKey", "404") or status == 404:
                return None
            raise self._fail("reading", key, exc) from None
        except bex.BotoCoreError as exc:
            raise self._fail("reading", key, exc) from None

    def put(self, key: str, data: bytes, *, if_match: Optional[str] = None, if_absent: bool = False) -> str:
        """Write ``key`` if it is still version ``if_match`` (or, ``if_absent``, does not exist);
        returns the new ETag. :class:`Conflict` when the condition fails."""
        import botocore.exceptions as bex

        kw = {"IfMatch": if_match} if if_match else {"IfNoneMatch": "*"} if if_absent else {}
        try:
            return self.client.put_object(Bucket=self.bucket, Key=key, Body=data, **kw)["ETag"]
        except bex.ClientError as exc:
            code, status = _code(exc)
            if status in (409, 412) or code in ("PreconditionFailed", "ConditionalRequestConflict"):
                raise Conflict(code) from None
            if if_match and (status == 404 or code == "NoSuchKey"):  # replaced by a deletion meanwhile
                raise Conflict(code) from None
            raise self._fail("writing", key, exc) from None
        except bex.BotoCoreError as exc:
            raise self._fail("writing", key, exc) from None

    def delete(self, key: str) -> None:
        """Delete one object (best effort: what is left is vacuumed later)."""
        import botocore.exceptions as bex

        try:
            self.client.delete_object(Bucket=self.bucket, Key=key)
        except (bex.ClientError, bex.BotoCoreError):
            pass

    def delete_prefix(self, prefix: str) -> None:
        """Delete every object under ``prefix/`` (best effort), without leaving folder markers."""
        import botocore.exceptions as bex

        try:
            for page in self.client.get_paginator("list_objects_v2").paginate(Bucket=self.bucket,
                                                                               Prefix=prefix.rstrip("/") + "/"):
                keys = [{"Key": o["Key"]} for o in page.get("Contents", [])]
                if keys:
                    self.client.delete_objects(Bucket=self.bucket, Delete={"Objects": keys, "Quiet": True})
        except (bex.ClientError, bex.BotoCoreError):
            pass
