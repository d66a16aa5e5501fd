"""Who holds a processing attempt or a fleet refresh, whether that holder is still alive, and the
per-launcher refresh leases that make one refresh of a launcher at a time (docs/storage.md).

An **owner** is the text ``host:pid:start``: the host name, the process id and the process's start
time (``/proc/<pid>/stat`` field 22, clock ticks since boot; empty where there is no ``/proc``), so
that a pid reused by a later process is not taken for the owner. :func:`owner_alive` answers for an
owner on this host (the process exists and started at that time) and says "cannot tell" (None) for
another host's, where the caller falls back to a lease that expires (storage/catalog.py).

**Refresh leases** (``BoreStore.refresh_lease``): the folder store holds an ``flock`` on
``STORE/.leases/<launcher>.lock`` (released by the kernel when its process dies); the S3 store a
conditional object ``_leases/launcher_id=<launcher>.json`` with an expiry (:class:`ObjectLease`):
taken by a create-if-absent PUT, or by a PUT conditional on the ETag of an expired or released one
(or of one whose holder is a process of this host that is gone), renewed by the same compare-and-swap
every third of its time to live, released by writing it expired.
A holder that could not renew in time has lost it (:meth:`Lease.check` raises :class:`LeaseLost`).
"""
from __future__ import annotations

import fcntl
import json
import os
import socket
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator, Optional

from analytics.errors import StoreError

__all__ = ["Lease", "LeaseLost", "LeaseTimeout", "ObjectLease", "file_lease", "owner_alive", "parse_owner",
           "this_owner"]


def _start_ticks(pid: int) -> Optional[str]:
    """The process's start time in clock ticks since boot, or None when it does not exist (or is a
    zombie); "" when this system has no /proc to tell."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read().decode("ascii", "replace")
    except FileNotFoundError:
        return None
    except OSError:
        return ""
    # the command name (field 2) is in parentheses and may contain spaces: split after its last ')'
    fields = stat[stat.rfind(")") + 2:].split()
    if fields and fields[0] in ("Z", "X"):  # a zombie (killed, not yet reaped by its parent) or dead
        return None
    return fields[19] if len(fields) > 19 else ""


def this_owner() -> str:
    """This process as an owner: ``host:pid:start``."""
    pid = os.getpid()
    return f"{socket.gethostname()}:{pid}:{_start_ticks(pid) or ''}"


def parse_owner(owner: str) -> tuple[str, int, str] | None:
    """(host, pid, start) of an owner text, or None when it is not one."""
    host, _, rest = owner.rpartition(":")
    host, _, pid = host.rpartition(":")
    try:
        return host, int(pid), rest
    except ValueError:
        return None


def owner_alive(owner: Optional[str]) -> Optional[bool]:
    """True if ``owner`` is a live process of this host, False if it is gone (no such process, or a
    different process under its pid), None when this host cannot tell (another host, no owner)."""
    parsed = parse_owner(owner) if owner else None
    if parsed is None:
        return None
    host, pid, start = parsed
    if host != socket.gethostname():
        return None
    ticks = _start_ticks(pid)
    if ticks is None:
        return False
    if ticks and start:
        return ticks == start
    try:  # no /proc: does the pid exist at all?
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ---------------------------------------------------------------------------- refresh leases
class LeaseTimeout(StoreError):
    """Another process held the launcher's refresh lease for longer than the caller would wait."""


class LeaseLost(StoreError):
    """This process's lease expired before it could renew it (another may hold it now)."""


@dataclass
class Lease:
    """A held refresh lease: ``waited_s`` how long taking it waited for another holder."""
    launcher_id: str
    owner: str
    waited_s: float = 0.0
    lost: threading.Event = field(default_factory=threading.Event)

    def check(self) -> None:
        """Raise :class:`LeaseLost` if the lease was lost (before a commit that it guards)."""
        if self.lost.is_set():
            raise LeaseLost(f"launcher {self.launcher_id}: the refresh lease expired before it could be renewed")


def _when(epoch_s: float) -> str:
    return datetime.fromtimestamp(epoch_s, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


@contextmanager
def file_lease(path: Path, launcher_id: str, wait_s: float) -> Iterator[Lease]:
    """The folder store's lease: an exclusive ``flock`` on ``path``, waiting up to ``wait_s``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    owner = this_owner()
    with open(path, "a+") as fh:
        t0 = time.monotonic()
        pause, blocked = 0.02, False
        while True:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                blocked = True
                if time.monotonic() - t0 >= wait_s:
                    fh.seek(0)
                    holder = fh.read().strip() or "another process"
                    raise LeaseTimeout(f"launcher {launcher_id}: its refresh is held by {holder} (waited "
                                       f"{wait_s:.0f} s)", file=str(path)) from None
                time.sleep(pause)
                pause = min(pause * 1.5, 0.5)
        waited = time.monotonic() - t0 if blocked else 0.0
        try:
            fh.seek(0)
            fh.truncate()
            fh.write(f"{owner} since {_when(time.time())}\n")
            fh.flush()
            yield Lease(launcher_id, owner, waited)
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


class ObjectLease:
    """The S3 store's lease: object ``key`` of ``objects`` (a ``storage.s3cas.S3Objects``) holding
    ``{"launcher_id", "owner", "expires_at"}`` (epoch seconds, by the holder's clock: hosts' clocks
    must agree to well within ``ttl_s``)."""

    def __init__(self, objects, key: str, launcher_id: str, ttl_s: float = 60.0):
        self.objects, self.key, self.launcher_id, self.ttl_s = objects, key, launcher_id, float(ttl_s)
        self.etag: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _body(self, owner: str, expires_at: float) -> bytes:
        return json.dumps({"launcher_id": self.launcher_id, "owner": owner, "expires_at": expires_at}).encode()

    def acquire(self, wait_s: float) -> Lease:
        from .s3cas import Conflict

        owner = this_owner()
        t0 = time.monotonic()
        pause, blocked = 0.05, False
        while True:
            got = self.objects.get(self.key)
            try:
                if got is None:
                    self.etag = self.objects.put(self.key, self._body(owner, time.time() + self.ttl_s), if_absent=True)
                    break
                raw, etag = got
                try:
                    doc = json.loads(raw)
                    expires, holder = float(doc["expires_at"]), str(doc.get("owner"))
                except (ValueError, KeyError, TypeError):
                    expires, holder = 0.0, "?"  # unreadable: taken over like an expired one
                # expired, released, or held by a process of this host that is gone (kill -9): take it
                if expires <= time.time() or owner_alive(holder) is False:
                    self.etag = self.objects.put(self.key, self._body(owner, time.time() + self.ttl_s), if_match=etag)
                    break
            except Conflict:
                continue  # another process took or renewed it in between: look again
            if time.monotonic() - t0 >= wait_s:
                raise LeaseTimeout(f"launcher {self.launcher_id}: its refresh is held by {holder} until "
                                   f"{_when(expires)} (waited {wait_s:.0f} s)", file=f"s3://{self.objects.bucket}/{self.key}")
            blocked = True
            time.sleep(min(pause, max(0.01, expires - time.time()) + 0.01))
            pause = min(pause * 1.5, 1.0)
        lease = Lease(self.launcher_id, owner, time.monotonic() - t0 if blocked else 0.0)
        self._thread = threading.Thread(target=self._renew, args=(lease,), daemon=True,
                                        name=f"bore-lease-{self.launcher_id}")
        self._thread.start()
        return lease

    def _renew(self, lease: Lease) -> None:
        from .s3cas import Conflict

        deadline = time.time() + self.ttl_s
        while not self._stop.wait(self.ttl_s / 3):
            try:
                expires = time.time() + self.ttl_s
                self.etag = self.objects.put(self.key, self._body(lease.owner, expires), if_match=self.etag)
                deadline = expires
            except Conflict:
                lease.lost.set()
                return
            except StoreError:  # the server did not answer: try again, unless it is too late
                if time.time() >= deadline:
                    lease.lost.set()
                    return

    def release(self, lease: Lease) -> None:
        from .s3cas import Conflict

        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if not lease.lost.is_set():
            try:
                self.objects.put(self.key, self._body(lease.owner, 0.0), if_match=self.etag)
            except (Conflict, StoreError):
                pass  # lost meanwhile, or the server is away: it expires by itself
