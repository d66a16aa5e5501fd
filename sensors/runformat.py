"""Reading, validating and writing inspection runs (``bore-run/1``) and design profiles.

The contract is ``shared/spec/run-format.md``. A run that cannot be trusted is refused with a
:class:`RunFormatError` naming the file and the field; a single bad frame (fewer than
``min_points_per_frame`` finite points, or no finite range) is skipped and reported, not fatal.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analytics.errors import BoreError, ProfileError, RunFormatError
from analytics.frames import PaddedFrames, pad_frames_xy
from analytics.profile import BoreProfile
from storage.files import SAFE_ID, atomic_write_bytes, path_component  # noqa: F401 (re-exported)

RUN_FORMAT = "bore-run/1"
FRAMES_COLUMNS = {"frame": "int", "range_mm": "float", "spot_x_mm": "float", "spot_y_mm": "float"}
FRAMES_OPTIONAL = {"t_s": "float"}
POINTS_COLUMNS = {"frame": "int", "x_mm": "float", "y_mm": "float"}
MIN_POINTS_PER_FRAME = 50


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


@dataclass(frozen=True)
class SkippedFrame:
    frame: int
    reason: str


@dataclass(frozen=True)
class Run:
    """A validated run. ``frame`` (F,) are the frame numbers of the frames kept, in increasing
    order; ``points`` holds their profile points padded per frame (laser-plane mm); ``skipped`` lists
    the frames left out and why."""

    path: Path
    meta: RunMeta
    profile: BoreProfile
    frame: np.ndarray
    range_mm: np.ndarray
    spot_xy_mm: np.ndarray
    t_s: np.ndarray
    points: PaddedFrames
    skipped: tuple[SkippedFrame, ...]
    n_frames_total: int
    n_points_total: int

    @property
    def n_frames(self) -> int:
        return int(self.frame.size)


# ---------------------------------------------------------------------------- profiles
def load_profile(path: str | os.PathLike) -> BoreProfile:
    """Read and validate a ``bore-profile/1`` JSON file."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise ProfileError("file not found", file=str(p)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProfileError(f"not readable as JSON: {exc}", file=str(p)) from None
    try:
        return BoreProfile.from_dict(doc)
    except BoreError as exc:
        raise exc.with_file(str(p))


def default_profile_path() -> Path:
    """The profile shipped with the package (the contract's example, concave R60, 50 mm wide)."""
    return Path(__file__).with_name("profiles") / "concave-R60-w50.json"


# ---------------------------------------------------------------------------- run.json
def _require(doc: dict, key: str, file: str):
    if key not in doc:
        raise RunFormatError("required field is missing", file=file, field=key)
    return doc[key]


def _number(value: Any, file: str, field: str, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RunFormatError(f"expected a finite number, got {value!r}", file=file, field=field)
    if positive and value <= 0:
        raise RunFormatError(f"expected a positive number, got {value!r}", file=file, field=field)
    return float(value)


def _string(value: Any, file: str, field: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise RunFormatError(f"expected a non-empty string, got {value!r}", file=file, field=field)
    return value


def parse_time(value: Any, file: str, field: str) -> datetime:
    """UTC ISO-8601 time (``Z`` or an offset; a naive time is taken as UTC)."""
    if not isinstance(value, str):
        raise RunFormatError(f"expected an ISO-8601 time string, got {value!r}", file=file, field=field)
    try:
        t = datetime.fromisoformat(value.replace("Z", "+00:00") if value.endswith("Z") else value)
    except ValueError:
        raise RunFormatError(f"expected an ISO-8601 time such as 2026-12-01T08:00:00Z, got {value!r}",
                             file=file, field=field) from None
    return (t if t.tzinfo else t.replace(tzinfo=timezone.utc)).astimezone(timezone.utc)


def read_meta(run_dir: Path) -> RunMeta:
    """Read and validate ``run.json``."""
    file = str(run_dir / "run.json")
    try:
        doc = json.loads((run_dir / "run.json").read_text())
    except FileNotFoundError:
        raise RunFormatError("file not found", file=file) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunFormatError(f"not readable as JSON: {exc}", file=file) from None
    if not isinstance(doc, dict):
        raise RunFormatError("expected a JSON object", file=file)
    fmt = doc.get("format")
    if fmt != RUN_FORMAT:
        raise RunFormatError(f"expected '{RUN_FORMAT}', got {fmt!r}", file=file, field="format")
    run_id = _string(_require(doc, "run_id", file), file, "run_id")
    launcher_id = _string(_require(doc, "launcher_id", file), file, "launcher_id")
    shots = _require(doc, "shot_count", file)
    if isinstance(shots, float) and shots.is_integer():
        shots = int(shots)
    if isinstance(shots, bool) or not isinstance(shots, int) or shots < 0:
        raise RunFormatError(f"expected a non-negative integer, got {shots!r}", file=file, field="shot_count")
    started = parse_time(_require(doc, "started_at", file), file, "started_at")
    tr = _require(doc, "trolley", file)
    if not isinstance(tr, dict):
        raise RunFormatError(f"expected an object, got {tr!r}", file=file, field="trolley")
    trolley = Trolley(
        id=str(tr["id"]) if tr.get("id") is not None else None,
        wheelbase_mm=_number(_require(tr, "wheelbase_mm", file), file, "trolley.wheelbase_mm", positive=True),
        step_mm=_number(_require(tr, "step_mm", file), file, "trolley.step_mm", positive=True),
        reflector_to_laser_plane_mm=_number(_require(tr, "reflector_to_laser_plane_mm", file), file,
                                            "trolley.reflector_to_laser_plane_mm"),
    )
    range_offset = _number(_require(doc, "range_offset_mm", file), file, "range_offset_mm")
    notes = doc.get("notes") or ""
    if not isinstance(notes, str):
        raise RunFormatError(f"expected a string, got {notes!r}", file=file, field="notes")
    prof = doc.get("profile", "profile.json")
    if not isinstance(prof, str) or not prof:
        raise RunFormatError(f"expected a path to a bore-profile/1 file, got {prof!r}", file=file, field="profile")
    return RunMeta(run_id, launcher_id, int(shots), started, trolley, range_offset, notes, prof, doc)


# ---------------------------------------------------------------------------- run ids
def run_id_for(launcher_id: str, shots: int, repeat: int = 0) -> str:
    """The run id convention of the contract's example: ``L01-000600-a`` (repeat 0 -> a, 1 -> b, ...)."""
    return f"{launcher_id}-{shots:06d}-{chr(ord('a') + repeat)}"


def peek_run_id(run_dir: str | os.PathLike) -> str:
    """The id a run is known by before it is validated (catalog rows, the inbox, partitions): the
    ``run_id`` of its run.json when that is readable and a non-empty string, else the folder name
    (the run then fails validation with the reason, under that id)."""
    doc = peek_meta(run_dir)
    rid = doc.get("run_id")
    return rid if isinstance(rid, str) and rid.strip() else Path(run_dir).name


def peek_meta(run_dir: str | os.PathLike) -> dict:
    """run.json of a run as a dict, unvalidated; ``{}`` when it is missing or unreadable."""
    try:
        doc = json.loads((Path(run_dir) / "run.json").read_text())
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return {}
    return doc if isinstance(doc, dict) else {}


# ---------------------------------------------------------------------------- parquet tables
def _read_table(path: Path, required: dict, optional: dict) -> dict[str, np.ndarray]:
    file = str(path)
    if not path.is_file():
        raise RunFormatError("file not found", file=file)
    try:
        pf = pq.ParquetFile(path)  # one file: no dataset machinery (pyarrow.dataset costs ~0.05 s to import)
        schema = pf.schema_arrow
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... for damaged files
        raise RunFormatError(f"unreadable or truncated Parquet: {exc}", file=file) from None
    cols = {}
    wanted = dict(required)
    for name, kind in optional.items():
        if name in schema.names:
            wanted[name] = kind
    for name, kind in wanted.items():
        if name not in schema.names:
            raise RunFormatError("required column is missing", file=file, field=name)
        typ = schema.field(name).type
        ok = pa.types.is_integer(typ) if kind == "int" else pa.types.is_floating(typ)
        if not ok:
            expected = "an integer type (int32)" if kind == "int" else "a floating type (float32 or float64)"
            raise RunFormatError(f"expected {expected}, got {typ}", file=file, field=name)
    try:
        table = pf.read(columns=list(wanted))
    except Exception as exc:
        raise RunFormatError(f"unreadable or truncated Parquet: {exc}", file=file) from None
    for name, kind in wanted.items():
        col = table.column(name)
        if kind == "int" and col.null_count:
            raise RunFormatError(f"{col.null_count} null values; every row needs a frame number",
                                 file=file, field=name)
        arr = col.to_numpy(zero_copy_only=False)
        if kind == "int":
            cols[name] = arr if arr.dtype in (np.int32, np.int64) else arr.astype(np.int64)
        else:  # float32 points stay float32 until they are padded (memory of 5,000-frame runs)
            cols[name] = arr if arr.dtype in (np.float32, np.float64) else arr.astype(np.float64)
    del table
    return cols


def _examples(values: np.ndarray, n: int = 3) -> str:
    return ", ".join(str(int(v)) for v in values[:n]) + (", ..." if values.size > n else "")


def read_run(path: str | os.PathLike, min_points_per_frame: int = MIN_POINTS_PER_FRAME,
             require_done: bool = True) -> Run:
    """Read and validate a ``bore-run/1`` run directory.

    Raises RunFormatError (naming file and field) for: no ``DONE`` marker, a bad ``run.json``,
    an unreadable profile, unreadable or truncated Parquet, missing columns or wrong column types,
    duplicate or negative frame numbers, points of frames that ``frames.parquet`` lacks, and a run
    with no usable frame. Frames with fewer than ``min_points_per_frame`` finite points or a
    non-finite range are skipped and listed in ``Run.skipped``.
    """
    run_dir = Path(path)
    if not run_dir.is_dir():
        raise RunFormatError("not a run directory", file=str(run_dir))
    if require_done and not (run_dir / "DONE").exists():
        raise RunFormatError("run is incomplete: the DONE marker is missing (it is written last)",
                             file=str(run_dir / "DONE"))
    meta = read_meta(run_dir)
    prof_path = Path(meta.profile_ref)
    if not prof_path.is_absolute():
        prof_path = run_dir / prof_path
    try:
        profile = load_profile(prof_path)
    except ProfileError as exc:
        raise RunFormatError(exc.message, file=exc.file, field=exc.field) from None

    ffile = run_dir / "frames.parquet"
    fr = _read_table(ffile, FRAMES_COLUMNS, FRAMES_OPTIONAL)
    frame = fr["frame"]
    if frame.size == 0:
        raise RunFormatError("no frames", file=str(ffile), field="frame")
    if frame.min() < 0:
        raise RunFormatError(f"expected frame numbers 0..N-1, found negative ones ({_examples(frame[frame < 0])})",
                             file=str(ffile), field="frame")
    uniq, counts = np.unique(frame, return_counts=True)
    if (counts > 1).any():
        dup = uniq[counts > 1]
        raise RunFormatError(f"duplicate frame numbers: {_examples(dup)} ({dup.size} in all)",
                             file=str(ffile), field="frame")
    order = np.argsort(frame)
    frame = frame[order]
    range_mm = fr["range_mm"][order]
    spot = np.stack([fr["spot_x_mm"][order], fr["spot_y_mm"][order]], axis=1)
    t_s = fr["t_s"][order] if "t_s" in fr else np.full(frame.size, np.nan)

    pfile = run_dir / "points.parquet"
    pt = _read_table(pfile, POINTS_COLUMNS, {})
    pframe = pt.pop("frame")
    if frame[-1] == frame.size - 1:  # frames are 0..N-1, as the contract says: the number is the position
        pos = pframe
        unknown = (pframe < 0) | (pframe >= frame.size)
    else:
        pos = np.minimum(np.searchsorted(frame, pframe), frame.size - 1)
        unknown = frame[pos] != pframe
    if unknown.any():
        bad = np.unique(pframe[unknown])
        raise RunFormatError(f"points of {bad.size} frame(s) that frames.parquet lacks: {_examples(bad)}",
                             file=str(pfile), field="frame")
    x, y = pt.pop("x_mm"), pt.pop("y_mm")
    finite = np.isfinite(x) & np.isfinite(y)
    per_frame = np.bincount(pos[finite], minlength=frame.size)

    skipped = []
    bad_range = ~np.isfinite(range_mm)
    few = per_frame < min_points_per_frame
    for k in np.flatnonzero(bad_range | few):
        if bad_range[k]:
            reason = "range_mm is not finite"
        elif per_frame[k] == 0:
            reason = "no finite points"
        else:
            reason = f"{per_frame[k]} finite points (fewer than {min_points_per_frame})"
        skipped.append(SkippedFrame(int(frame[k]), reason))
    keep = ~(bad_range | few)
    if not keep.any():
        raise RunFormatError(f"no usable frame: all {frame.size} frames were skipped "
                             f"(first: frame {skipped[0].frame}, {skipped[0].reason})", file=str(pfile))
    sel = finite & keep[pos]
    n_sel = int(sel.sum())
    if n_sel == sel.size and keep.all():
        points = pad_frames_xy(pos, x, y, frame.size)
    else:
        new_pos = (np.cumsum(keep) - 1)[pos[sel]]
        points = pad_frames_xy(new_pos, x[sel], y[sel], int(keep.sum()))
    del pframe, pos, x, y, finite, sel
    return Run(run_dir, meta, profile, frame[keep], range_mm[keep], spot[keep], t_s[keep], points,
               tuple(skipped), int(frame.size), n_sel)


# ---------------------------------------------------------------------------- writing
def write_run(run_dir: str | os.PathLike, meta: dict, frames: dict[str, np.ndarray],
              points: dict[str, np.ndarray], profile: BoreProfile, extra: dict[str, Any] | None = None) -> Path:
    """Write a ``bore-run/1`` run directory atomically (built beside it, renamed into place, with
    ``DONE`` written last). An existing run directory of the same name is replaced.

    ``extra`` maps further relative file names to bytes, or to dicts of columns (written as
    Parquet); the simulator stores its ground truth this way.
    """
    final = Path(run_dir)
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.", suffix=".tmp"))
    try:
        (tmp / "run.json").write_text(json.dumps(meta, indent=2) + "\n")
        (tmp / "profile.json").write_text(json.dumps(profile.to_dict(), indent=2) + "\n")
        ftab = pa.table({
            "frame": pa.array(frames["frame"], pa.int32()),
            "range_mm": pa.array(frames["range_mm"], pa.float64()),
            "spot_x_mm": pa.array(frames["spot_x_mm"], pa.float64()),
            "spot_y_mm": pa.array(frames["spot_y_mm"], pa.float64()),
            **({"t_s": pa.array(frames["t_s"], pa.float64())} if "t_s" in frames else {}),
        })
        pq.write_table(ftab, tmp / "frames.parquet")
        ptab = pa.table({"frame": pa.array(points["frame"], pa.int32()),
                         "x_mm": pa.array(points["x_mm"]), "y_mm": pa.array(points["y_mm"])})
        pq.write_table(ptab, tmp / "points.parquet", row_group_size=1 << 20)
        for name, content in (extra or {}).items():
            target = tmp / name
            target.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(content, bytes):
                target.write_bytes(content)
            else:
                pq.write_table(pa.table(content), target)
        (tmp / "DONE").write_text("")
        if final.exists():
            trash = Path(tempfile.mkdtemp(dir=final.parent, prefix=f".{final.name}.", suffix=".old"))
            os.replace(final, trash / final.name)
            os.replace(tmp, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
