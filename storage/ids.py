"""Launcher and run ids: the one policy for what an id may be, and its reversible folder encoding.

An id is text and round-trips exactly, as PostgreSQL text does: no normalisation, no case folding.
What is allowed (:func:`id_problem` says why a value is not):

* 1 to :data:`ID_MAX_CHARS` (64) characters and at most :data:`ID_MAX_BYTES` (128) bytes of UTF-8
  (so 64 Latin or Cyrillic characters, 42 CJK, 32 emoji);
* printable characters only: no control characters (NUL, tab, newline, ...; Unicode category Cc),
  no format characters (Cf: bidirectional overrides, zero-width spaces), no surrogates, private-use
  or unassigned code points (Cs, Co, Cn), no line or paragraph separators (Zl, Zp);
* no leading or trailing whitespace.

A store names a partition folder by :func:`encode_id`: ASCII letters, digits, ``_``, ``-`` and every
non-ASCII character stay as they are; every other ASCII character (``%``, ``/``, ``=``, ``.``, space,
quotes, glob characters ``*?[]{}``, ...) becomes ``%XX``. The map is injective and
:func:`decode_id` inverts it, but the views read ids from the data, never from folder names. An
encoded id is at most 3 x 64 = 192 bytes, within the 255-byte file name limit of Linux file systems
and S3 keys. (On case-insensitive file systems, macOS and Windows, ids differing only in case would
share a folder; the store is built for Linux.)
"""
from __future__ import annotations

import re
import unicodedata

__all__ = ["ID_MAX_CHARS", "ID_MAX_BYTES", "id_problem", "check_id", "encode_id", "decode_id"]

#: The longest id, in characters and in UTF-8 bytes.
ID_MAX_CHARS = 64
ID_MAX_BYTES = 128

_BAD_CATEGORIES = {"Cc": "a control character", "Cf": "a format character", "Cs": "a surrogate",
                   "Co": "a private-use character", "Cn": "an unassigned code point",
                   "Zl": "a line separator", "Zp": "a paragraph separator"}

_KEEP = re.compile(r"[A-Za-z0-9_\-]|[^\x00-\x7f]")


def id_problem(value: object) -> str | None:
    """Why ``value`` is not a valid launcher or run id (one phrase), or None if it is one."""
    if not isinstance(value, str):
        return f"expected text, got {type(value).__name__}"
    if not value:
        return "expected a non-empty id"
    if len(value) > ID_MAX_CHARS:
        return f"expected at most {ID_MAX_CHARS} characters, got {len(value)}"
    try:
        n_bytes = len(value.encode("utf-8"))
    except UnicodeEncodeError:
        return "contains a surrogate (not valid Unicode text)"
    if n_bytes > ID_MAX_BYTES:
        return f"expected at most {ID_MAX_BYTES} bytes of UTF-8, got {n_bytes}"
    for i, ch in enumerate(value):
        what = _BAD_CATEGORIES.get(unicodedata.category(ch))
        if what is not None:
            return f"contains {what} (U+{ord(ch):04X}) at position {i}"
    if value != value.strip():
        return "has leading or trailing whitespace"
    return None


def check_id(value: object, what: str = "id") -> str:
    """``value`` if it is a valid id, else ``ValueError`` naming ``what`` and the problem."""
    problem = id_problem(value)
    if problem is not None:
        raise ValueError(f"{what}: {problem}")
    return value  # type: ignore[return-value]


def encode_id(value: str) -> str:
    """``value`` as one folder-name component (reversible, see the module docstring)."""
    return "".join(ch if _KEEP.fullmatch(ch) else "%%%02X" % ord(ch) for ch in value)


def decode_id(name: str) -> str:
    """The id that :func:`encode_id` encoded as ``name``."""
    return re.sub(r"%([0-9A-F]{2})", lambda m: chr(int(m.group(1), 16)), name)
