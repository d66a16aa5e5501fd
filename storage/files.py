"""Small file helpers shared by the store and the run formats: atomic writes and safe path components
(the latter is ``storage.ids.encode_id``, the one folder encoding).

``sensors.runformat`` (run directories), ``sensors.raw``, ``sensors.camera`` and the folder store
(``storage.store``, ``storage.base``) all write through :func:`atomic_write_bytes`; ``storage`` does
not import ``sensors``.
"""
from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path

__all__ = ["SAFE_ID", "atomic_write_bytes", "fsync_dir", "make_dirs", "path_component", "write_new_file"]


def _umask() -> int:
    """The process umask, read without changing it (os.umask would race with other threads)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    return 0o022


def atomic_write_bytes(path: Path, data: bytes, fsync: bool = True) -> None:
    """Write a file atomically: a temporary file in the same folder, then rename. ``fsync=False`` for
    files that can be rebuilt (readers still see the old or the new content whole after a process
    crash; only a power loss could leave the new one empty)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; readers of a shared store need the usual mode
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


#: Characters outside this class are encoded by the OLD, lossy encoding (kept for what re-exports it;
#: nothing in storage uses it).
SAFE_ID = re.compile(r"[^A-Za-z0-9._-]")


def path_component(value: str) -> str:
    """A run or launcher id as one path component: ``storage.ids.encode_id`` (reversible). Kept for
    ``sensors.runformat``'s re-export; new code calls ``encode_id``."""
    from .ids import encode_id

    return encode_id(value)


def fsync_dir(path: Path) -> None:
    """Make a folder's entries durable (a new or renamed file in it survives a power loss)."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_new_file(path: Path, data: bytes, fsync: bool = True) -> None:
    """Create ``path`` (it must not exist: write-once) with ``data``; fsynced unless ``fsync=False``
    (the folder holding it is the caller's to fsync)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        if fsync:
            os.fsync(fd)
    finally:
        os.close(fd)


def make_dirs(path: Path) -> list[Path]:
    """``mkdir -p path``; returns the folders it created, outermost first."""
    missing = []
    p = Path(path)
    while not p.exists():
        missing.append(p)
        p = p.parent
    created = []
    for d in reversed(missing):
        try:
            d.mkdir()
            created.append(d)
        except FileExistsError:
            pass
    return created
