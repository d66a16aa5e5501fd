"""Who holds a processing attempt or a fleet refresh, and whether that holder is still alive.

An **owner** is the text ``host:pid:start``: the host name, the process id and the process's start
time (``/proc/<pid>/stat`` field 22, clock ticks since boot; empty where there is no ``/proc``), so
that a pid reused by a later process is not taken for the owner. :func:`owner_alive` answers for an
owner on this host (the process exists and started at that time) and says "cannot tell" (None) for
another host's, where the caller falls back to a lease that expires (storage/catalog.py).
"""
from __future__ import annotations

import os
import socket
from typing import Optional

__all__ = ["this_owner", "owner_alive", "parse_owner"]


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
