"""Reading, validating and writing inspection runs (``bore-run/1``) and design profiles.

The contract is ``shared/spec/run-format.md``. A run that cannot be trusted is refused with a
:class:`RunFormatError` naming the file and the field; a single bad frame (fewer than
``min_points_per_frame`` finite points, or no finite range) is skipped and reported, not fatal.
What cannot be a real inspection is refused too, within the bounds of
:class:`analytics.plausibility.InputBounds` (file sizes, counts, geometry, scale): ``run.json`` in
:mod:`sensors.runmeta`, the tables in :mod:`sensors.runtables`. A run's points are held padded when
that costs at most twice the points, else packed (:class:`analytics.frames.RaggedFrames`): memory
follows the points, not the largest frame times the frames.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analytics.errors import BoreError, ProfileError, RunFormatError
from analytics.frames import PaddedFrames, RaggedFrames, frames_from_columns
from analytics.plausibility import DEFAULT_BOUNDS, InputBounds
from analytics.profile import BoreProfile
from analytics.profile_checks import contour_polyline

from .inputfiles import read_json
from .runmeta import (RUN_FORMAT, RunMeta, Trolley, parse_time, peek_meta, peek_run_id, read_meta,  # noqa: F401
                      run_id_for)
from .runtables import (check_point_counts, check_point_extent, check_ranges, check_spots, check_z, examples,
                        read_table)

FRAMES_COLUMNS = {"frame": "int", "range_mm": "float", "spot_x_mm": "float", "spot_y_mm": "float"}
FRAMES_OPTIONAL = {"t_s": "float"}
POINTS_COLUMNS = {"frame": "int", "x_mm": "float", "y_mm": "float"}
MIN_POINTS_PER_FRAME = 50


@dataclass(frozen=True)
class SkippedFrame:
    frame: int
    reason: str


@dataclass(frozen=True)
class Run:
    """A validated run. ``frame`` (F,) are the frame numbers of the frames kept, in increasing
    order; ``points`` holds their profile points (laser-plane mm), padded per frame when that costs
    at most twice the points, else packed frame after frame (:func:`analytics.frames.frames_from_columns`);
    ``skipped`` lists the frames left out and why."""

    path: Path
    meta: RunMeta
    profile: BoreProfile
    frame: np.ndarray
    range_mm: np.ndarray
    spot_xy_mm: np.ndarray
    t_s: np.ndarray
    points: PaddedFrames | RaggedFrames
    skipped: tuple[SkippedFrame, ...]
    n_frames_total: int
    n_points_total: int

    @property
    def n_frames(self) -> int:
        return int(self.frame.size)


# ---------------------------------------------------------------------------- profiles
def load_profile(path: str | os.PathLike, bounds: InputBounds = DEFAULT_BOUNDS) -> BoreProfile:
    """Read and validate a ``bore-profile/1`` JSON file (a regular file of at most
    ``bounds.max_json_bytes``: no /dev/zero)."""
    p = Path(path)
    doc = read_json(p, ProfileError, bounds)
    try:
        return BoreProfile.from_dict(doc, bounds)
    except BoreError as exc:
        raise exc.with_file(str(p))


def default_profile_path() -> Path:
    """The profile shipped with the package (the contract's example, concave R60, 50 mm wide)."""
    return Path(__file__).with_name("profiles") / "concave-R60-w50.json"


# ---------------------------------------------------------------------------- reading a run
def read_run(path: str | os.PathLike, min_points_per_frame: int = MIN_POINTS_PER_FRAME,
             require_done: bool = True, bounds: InputBounds = DEFAULT_BOUNDS) -> Run:
    """Read and validate a ``bore-run/1`` run directory.

    Raises RunFormatError (naming file and field) for: no ``DONE`` marker, a bad ``run.json``,
    an unreadable profile, unreadable or truncated Parquet, missing columns or wrong column types,
    duplicate or negative frame numbers, points of frames that ``frames.parquet`` lacks, and what
    cannot be a real inspection (``bounds``): files or tables beyond their size, a frame of too many
    points, ranges, spots or points beyond the bore, points whose scale does not fit the profile's,
    fewer than ``bounds.min_frames`` usable frames, z not strictly increasing, a z step that does
    not match ``trolley.step_mm``. Frames with fewer than ``min_points_per_frame`` finite points or a
    non-finite range are skipped and listed in ``Run.skipped``.
    """
    run_dir = Path(path)
    if not run_dir.is_dir():
        raise RunFormatError("not a run directory", file=str(run_dir))
    if require_done and not (run_dir / "DONE").exists():
        raise RunFormatError("run is incomplete: the DONE marker is missing (it is written last)",
                             file=str(run_dir / "DONE"))
    meta = read_meta(run_dir, bounds)
    prof_path = Path(meta.profile_ref)
    if not prof_path.is_absolute():
        prof_path = run_dir / prof_path
    try:
        profile = load_profile(prof_path, bounds)
    except ProfileError as exc:
        if exc.field is None and "profile" in meta.raw:  # the file run.json names is missing or no regular file
            raise RunFormatError(f"{exc.file}: {exc.message}", file=str(run_dir / "run.json"), field="profile") from None
        raise RunFormatError(exc.message, file=exc.file, field=exc.field) from None
    verts = contour_polyline(profile.segments)[0]
    box_mm = tuple(verts.max(axis=0) - verts.min(axis=0))
    radius_mm = float(np.hypot(*(verts - np.asarray(profile.centroid)).T).max())

    ffile = run_dir / "frames.parquet"
    fr = read_table(ffile, FRAMES_COLUMNS, FRAMES_OPTIONAL, bounds.max_frames, bounds)
    frame = fr["frame"]
    if frame.size == 0:
        raise RunFormatError("no frames", file=str(ffile), field="frame")
    if frame.min() < 0:
        raise RunFormatError(f"expected frame numbers 0..N-1, found negative ones ({examples(frame[frame < 0])})",
                             file=str(ffile), field="frame")
    uniq, counts = np.unique(frame, return_counts=True)
    if (counts > 1).any():
        dup = uniq[counts > 1]
        raise RunFormatError(f"duplicate frame numbers: {examples(dup)} ({dup.size} in all)",
                             file=str(ffile), field="frame")
    order = np.argsort(frame)
    frame = frame[order]
    range_mm = np.asarray(fr["range_mm"][order], dtype=np.float64)
    check_ranges(frame, range_mm, str(ffile), bounds)
    spot = check_spots(frame, np.stack([fr["spot_x_mm"][order], fr["spot_y_mm"][order]], axis=1).astype(np.float64),
                       profile.centroid, radius_mm, str(ffile), bounds)
    t_s = fr["t_s"][order] if "t_s" in fr else np.full(frame.size, np.nan)

    pfile = run_dir / "points.parquet"
    pt = read_table(pfile, POINTS_COLUMNS, {}, bounds.max_points, bounds)
    pframe = pt.pop("frame")
    if frame[-1] == frame.size - 1:  # frames are 0..N-1, as the contract says: the number is the position
        pos = pframe
        unknown = (pframe < 0) | (pframe >= frame.size)
    else:
        pos = np.minimum(np.searchsorted(frame, pframe), frame.size - 1)
        unknown = frame[pos] != pframe
    if unknown.any():
        bad = np.unique(pframe[unknown])
        raise RunFormatError(f"points of {bad.size} frame(s) that frames.parquet lacks: {examples(bad)}",
                             file=str(pfile), field="frame")
    counts_all = np.bincount(pos, minlength=frame.size)
    check_point_counts(frame, counts_all, str(pfile), bounds)
    x, y = pt.pop("x_mm"), pt.pop("y_mm")
    finite = np.isfinite(x) & np.isfinite(y)
    all_finite = bool(finite.all())
    fx, fy = (x, y) if all_finite else (x[finite], y[finite])
    fpos = pos if all_finite else None

    def frames_of(k):  # frame numbers of the finite points k, for a message
        return frame[(fpos if fpos is not None else pos[finite])[k]]
    check_point_extent(frames_of, fx, fy, profile, box_mm, radius_mm, (str(pfile), str(prof_path)), bounds)
    del fx, fy
    per_frame = counts_all if all_finite else np.bincount(pos[finite], minlength=frame.size)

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
    z_mm = range_mm[keep] + meta.range_offset_mm + meta.trolley.reflector_to_laser_plane_mm  # eq. 4
    check_z(frame[keep], z_mm, meta.trolley.step_mm, bounds.min_frames, (str(ffile), str(run_dir / "run.json")),
            bounds)
    sel = finite & keep[pos]
    n_sel = int(sel.sum())
    if n_sel == sel.size and keep.all():
        points = frames_from_columns(pos, x, y, frame.size, per_frame)
    else:
        new_pos = (np.cumsum(keep) - 1)[pos[sel]]
        points = frames_from_columns(new_pos, x[sel], y[sel], int(keep.sum()), per_frame[keep])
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
        pq.write_table(ftab, tmp / "frames.parquet", write_page_checksum=True)
        ptab = pa.table({"frame": pa.array(points["frame"], pa.int32()),
                         "x_mm": pa.array(points["x_mm"]), "y_mm": pa.array(points["y_mm"])})
        pq.write_table(ptab, tmp / "points.parquet", row_group_size=1 << 20, write_page_checksum=True)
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
