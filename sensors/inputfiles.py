"""Reading a run's files defensively: only regular files within a size bound are opened for reading
(no ``/dev/zero``, FIFO or device, no 10 GB file), and JSON is checked for nesting depth before
anything walks it. The bounds are :class:`analytics.plausibility.InputBounds`."""
from __future__ import annotations

import json
import os
import stat
from pathlib import Path
from typing import Type

from analytics.errors import BoreError
from analytics.plausibility import DEFAULT_BOUNDS, InputBounds

__all__ = ["regular_file_size", "read_bounded_bytes", "read_json", "json_depth"]


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a regular file"


def regular_file_size(path: Path, max_bytes: int, error: Type[BoreError]) -> int:
    """The size of ``path`` if it is a regular file of at most ``max_bytes`` (symbolic links are
    followed), else ``error`` naming the file (``file not found`` when it does not exist)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error("file not found", file=str(path)) from None
    except OSError as exc:
        raise error(f"cannot be read: {exc.strerror or exc}", file=str(path)) from None
    if not stat.S_ISREG(st.st_mode):
        raise error(f"expected a regular file, got {_kind(st.st_mode)}", file=str(path))
    if st.st_size > max_bytes:
        raise error(f"file of {st.st_size:,} bytes; expected at most {max_bytes:,}", file=str(path))
    return int(st.st_size)


def read_bounded_bytes(path: Path, max_bytes: int, error: Type[BoreError]) -> bytes:
    """The bytes of the regular file ``path`` (at most ``max_bytes``). The file is opened without
    blocking and checked by ``fstat`` before it is read, so a FIFO or device swapped in after the
    check is not read either, and at most ``max_bytes + 1`` bytes are ever read."""
    regular_file_size(path, max_bytes, error)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise error(f"cannot be read: {exc.strerror or exc}", file=str(path)) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"expected a regular file, got {_kind(st.st_mode)}", file=str(path))
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(max_bytes + 1)
    except OSError as exc:
        raise error(f"cannot be read: {exc.strerror or exc}", file=str(path)) from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise error(f"file larger than {max_bytes:,} bytes", file=str(path))
    return data


def json_depth(doc, limit: int) -> int:
    """Nesting depth of a parsed JSON value (a scalar is 0), counted without recursion and stopped
    once it exceeds ``limit``."""
    depth, stack = 0, [(doc, 1)]
    while stack:
        node, d = stack.pop()
        if isinstance(node, (dict, list)):
            depth = max(depth, d)
            if depth > limit:
                return depth
            stack.extend((v, d + 1) for v in (node.values() if isinstance(node, dict) else node))
    return depth


def read_json(path: Path, error: Type[BoreError], bounds: InputBounds = DEFAULT_BOUNDS):
    """The parsed JSON of ``path``: a regular file of at most ``bounds.max_json_bytes``, UTF-8, nested
    at most ``bounds.max_json_depth`` deep; else ``error`` naming the file."""
    data = read_bounded_bytes(path, bounds.max_json_bytes, error)
    try:
        doc = json.loads(data.decode("utf-8"))
    except RecursionError:
        raise error(f"JSON nested too deeply (at most {bounds.max_json_depth} levels)", file=str(path)) from None
    except (UnicodeDecodeError, ValueError) as exc:
        raise error(f"not readable as JSON: {exc}", file=str(path)) from None
    if json_depth(doc, bounds.max_json_depth) > bounds.max_json_depth:
        raise error(f"JSON nested too deeply (at most {bounds.max_json_depth} levels)", file=str(path))
    return doc
