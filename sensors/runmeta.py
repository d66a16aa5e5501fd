"""``run.json`` of a ``bore-run/1`` run: read defensively, validated field by field.

Ids follow :mod:`storage.ids` (the one id policy); numbers are finite and within the bounds of
:class:`analytics.plausibility.InputBounds` (a shot count of 10**18, a 1e-12 mm step or a 1e300 mm
offset cannot be a real inspection). Every refusal is a :class:`RunFormatError` naming ``run.json``
and the dotted field.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from analytics.errors import BoreError, RunFormatError
from analytics.plausibility import DEFAULT_BOUNDS, InputBounds
from storage.ids import id_problem

from .inputfiles import read_json

__all__ = ["RUN_FORMAT", "Trolley", "RunMeta", "parse_time", "read_meta", "peek_meta", "peek_run_id", "run_id_for"]

RUN_FORMAT = "bore-run/1"


@dataclass(frozen=True)
class Trolley:
    id: str | None
    wheelbase_mm: float
    step_mm: float
    reflector_to_laser_plane_mm: float


@dataclass(frozen=True)
class RunMeta:
    """``run.json`` of a run, validated."""

    run_id: str
    launcher_id: str
    shot_count: int
    started_at: datetime
    trolley: Trolley
    range_offset_mm: float
    notes: str
    profile_ref: str
    raw: dict


def _require(doc: dict, key: str, file: str, prefix: str = ""):
    if key not in doc:
        raise RunFormatError("required field is missing", file=file, field=prefix + key)
    return doc[key]


def _number(value: Any, file: str, field: str, lo: float, hi: float) -> float:
    """A finite JSON number in [lo, hi] (bools and strings refused; huge ints refused unconverted)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RunFormatError(f"expected a number, got {value!r}"[:200], file=file, field=field)
    if isinstance(value, int) and not -1e300 < value < 1e300:  # float(10**400) would overflow
        raise RunFormatError(f"expected {lo:g} <= value <= {hi:g} mm, got an integer of {len(str(abs(value)))} digits",
                             file=file, field=field)
    v = float(value)
    if not math.isfinite(v):
        raise RunFormatError(f"expected a finite number, got {value!r}", file=file, field=field)
    if not lo <= v <= hi:
        raise RunFormatError(f"expected {lo:g} <= value <= {hi:g} mm, got {v:g}", file=file, field=field)
    return v


def _id(value: Any, file: str, field: str) -> str:
    problem = id_problem(value)
    if problem is not None:
        raise RunFormatError(problem, file=file, field=field)
    return value


def parse_time(value: Any, file: str, field: str) -> datetime:
    """UTC ISO-8601 time (``Z`` or an offset; a naive time is taken as UTC)."""
    if not isinstance(value, str) or len(value) > 64:
        raise RunFormatError(f"expected an ISO-8601 time string, got {value!r}"[:200], file=file, field=field)
    try:
        t = datetime.fromisoformat(value.replace("Z", "+00:00") if value.endswith("Z") else value)
        return (t if t.tzinfo else t.replace(tzinfo=timezone.utc)).astimezone(timezone.utc)
    except (ValueError, OverflowError):
        raise RunFormatError(f"expected an ISO-8601 time such as 2026-12-01T08:00:00Z, got {value!r}",
                             file=file, field=field) from None


def _shot_count(value: Any, file: str, bounds: InputBounds) -> int:
    if isinstance(value, float) and value.is_integer() and abs(value) <= bounds.max_shot_count:
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, int):
        raise RunFormatError(f"expected a non-negative integer, got {value!r}"[:200], file=file, field="shot_count")
    if value < 0:
        raise RunFormatError(f"expected a non-negative integer, got {value}", file=file, field="shot_count")
    if value > bounds.max_shot_count:
        shown = value if value < 10**30 else f"an integer of {len(str(value))} digits"
        raise RunFormatError(f"expected 0 <= shot_count <= {bounds.max_shot_count:,}, got {shown}",
                             file=file, field="shot_count")
    return value


def read_meta(run_dir: Path, bounds: InputBounds = DEFAULT_BOUNDS) -> RunMeta:
    """Read and validate ``run.json`` (a regular file of at most ``bounds.max_json_bytes``)."""
    file = str(run_dir / "run.json")
    doc = read_json(run_dir / "run.json", RunFormatError, bounds)
    if not isinstance(doc, dict):
        raise RunFormatError("expected a JSON object", file=file)
    fmt = doc.get("format")
    if fmt != RUN_FORMAT:
        raise RunFormatError(f"expected '{RUN_FORMAT}', got {fmt!r}"[:200], file=file, field="format")
    run_id = _id(_require(doc, "run_id", file), file, "run_id")
    launcher_id = _id(_require(doc, "launcher_id", file), file, "launcher_id")
    shots = _shot_count(_require(doc, "shot_count", file), file, bounds)
    started = parse_time(_require(doc, "started_at", file), file, "started_at")
    tr = _require(doc, "trolley", file)
    if not isinstance(tr, dict):
        raise RunFormatError(f"expected an object, got {tr!r}"[:200], file=file, field="trolley")
    tid = tr.get("id")
    if isinstance(tid, int) and not isinstance(tid, bool) and abs(tid) < 10**18:
        tid = str(tid)
    if tid is not None:
        _id(tid, file, "trolley.id")
    b = bounds
    trolley = Trolley(
        id=tid,
        wheelbase_mm=_number(_require(tr, "wheelbase_mm", file, "trolley."), file, "trolley.wheelbase_mm",
                             b.min_wheelbase_mm, b.max_wheelbase_mm),
        step_mm=_number(_require(tr, "step_mm", file, "trolley."), file, "trolley.step_mm", b.min_step_mm, b.max_step_mm),
        reflector_to_laser_plane_mm=_number(_require(tr, "reflector_to_laser_plane_mm", file, "trolley."), file,
                                            "trolley.reflector_to_laser_plane_mm",
                                            -b.max_abs_reflector_to_laser_plane_mm, b.max_abs_reflector_to_laser_plane_mm),
    )
    range_offset = _number(_require(doc, "range_offset_mm", file), file, "range_offset_mm",
                           -b.max_abs_range_offset_mm, b.max_abs_range_offset_mm)
    notes = doc.get("notes") or ""
    if not isinstance(notes, str):
        raise RunFormatError(f"expected a string, got {notes!r}"[:200], file=file, field="notes")
    prof = doc.get("profile", "profile.json")
    if not isinstance(prof, str) or not prof or "\x00" in prof or len(prof) > 4096:
        raise RunFormatError(f"expected a path to a bore-profile/1 file, got {prof!r}"[:200], file=file, field="profile")
    return RunMeta(run_id, launcher_id, shots, started, trolley, range_offset, notes, prof, doc)


def run_id_for(launcher_id: str, shots: int, repeat: int = 0) -> str:
    """The run id convention of the contract's example: ``L01-000600-a`` (repeat 0 -> a, 1 -> b, ...)."""
    return f"{launcher_id}-{shots:06d}-{chr(ord('a') + repeat)}"


def peek_run_id(run_dir: str | os.PathLike) -> str:
    """The id a run is known by before it is validated (catalog rows, the inbox, partitions): the
    ``run_id`` of its run.json when that is readable and a valid id (:mod:`storage.ids`), else the
    folder name (the run then fails validation with the reason, under that id)."""
    rid = peek_meta(run_dir).get("run_id")
    return rid if id_problem(rid) is None else Path(run_dir).name


def peek_meta(run_dir: str | os.PathLike) -> dict:
    """run.json of a run as a dict, unvalidated (read within the same bounds as :func:`read_meta`);
    ``{}`` when it is missing, unreadable or not an object."""
    try:
        doc = read_json(Path(run_dir) / "run.json", RunFormatError)
    except BoreError:
        return {}
    return doc if isinstance(doc, dict) else {}
