"""The two Parquet tables of a ``bore-run/1`` run, read within bounds and checked for plausibility.

Every refusal is a :class:`RunFormatError` naming the file and the column; the bounds are
:class:`analytics.plausibility.InputBounds`. Reading: a regular file of at most
``max_parquet_bytes``, at most ``max_frames`` / ``max_points`` rows (from the footer, before any data
page is read), page checksums verified where the writer stored them (:func:`sensors.runformat.write_run`
does), any decoding error reported as unreadable.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from analytics.errors import RunFormatError
from analytics.plausibility import DEFAULT_BOUNDS, InputBounds, far_points, scale_problem

from .inputfiles import regular_file_size

__all__ = ["read_table", "examples", "check_ranges", "check_z", "check_spots", "check_point_counts",
           "check_point_extent"]


def examples(values: np.ndarray, n: int = 3) -> str:
    return ", ".join(str(int(v)) for v in values[:n]) + (", ..." if values.size > n else "")


def _unreadable(file: str, exc: BaseException) -> RunFormatError:
    text = " ".join(str(exc).split())[:300]
    return RunFormatError(f"unreadable or truncated Parquet ({type(exc).__name__}: {text})", file=file)


def read_table(path: Path, required: dict, optional: dict, max_rows: int,
               bounds: InputBounds = DEFAULT_BOUNDS) -> dict[str, np.ndarray]:
    """The columns ``required`` (name -> "int" | "float") and those of ``optional`` present, as
    NumPy arrays (ints as int32/int64, floats as float32/float64)."""
    file = str(path)
    regular_file_size(path, bounds.max_parquet_bytes, RunFormatError)
    try:
        # one file: no dataset machinery (pyarrow.dataset costs ~0.05 s to import)
        pf = pq.ParquetFile(path, page_checksum_verification=True)
        schema = pf.schema_arrow
        n_rows = pf.metadata.num_rows
    except Exception as exc:  # pyarrow raises ArrowInvalid, OSError, ... for damaged files
        raise _unreadable(file, exc) from None
    if n_rows > max_rows:
        raise RunFormatError(f"{n_rows:,} rows; expected at most {max_rows:,}", file=file)
    wanted = dict(required)
    for name, kind in optional.items():
        if name in schema.names:
            wanted[name] = kind
    for name, kind in wanted.items():
        if name not in schema.names:
            raise RunFormatError("required column is missing", file=file, field=name)
        if schema.names.count(name) > 1:
            raise RunFormatError("column appears more than once", file=file, field=name)
        typ = schema.field(name).type
        ok = pa.types.is_integer(typ) if kind == "int" else pa.types.is_floating(typ)
        if not ok:
            expected = "an integer type (int32)" if kind == "int" else "a floating type (float32 or float64)"
            raise RunFormatError(f"expected {expected}, got {typ}", file=file, field=name)
    try:
        table = pf.read(columns=list(wanted))
    except Exception as exc:
        raise _unreadable(file, exc) from None
    if table.num_rows != n_rows:
        raise RunFormatError(f"{table.num_rows:,} rows read, the footer says {n_rows:,}", file=file)
    cols = {}
    for name, kind in wanted.items():
        col = table.column(name)
        if kind == "int" and col.null_count:
            raise RunFormatError(f"{col.null_count} null values; every row needs a frame number",
                                 file=file, field=name)
        arr = col.to_numpy(zero_copy_only=False)
        if kind == "int":
            if arr.dtype == np.uint64 and arr.size and arr.max() > np.iinfo(np.int64).max:
                raise RunFormatError("frame numbers beyond int64", file=file, field=name)
            cols[name] = arr if arr.dtype in (np.int32, np.int64) else arr.astype(np.int64)
        else:  # float16 is widened; float32 points stay float32 until they are packed
            cols[name] = arr if arr.dtype in (np.float32, np.float64) else arr.astype(np.float64)
    del table
    return cols


def check_ranges(frame: np.ndarray, range_mm: np.ndarray, file: str, bounds: InputBounds) -> None:
    """Every finite ``range_mm`` within +-``max_abs_range_mm`` (non-finite ones are skipped frames)."""
    with np.errstate(invalid="ignore"):
        bad = np.isfinite(range_mm) & (np.abs(range_mm) > bounds.max_abs_range_mm)
    if bad.any():
        k = np.flatnonzero(bad)
        raise RunFormatError(f"frame(s) {examples(frame[k])} ({k.size} in all): range_mm {range_mm[k[0]]:.6g}; "
                             f"expected |range_mm| <= {bounds.max_abs_range_mm:g} mm", file=file, field="range_mm")


def check_z(frame: np.ndarray, z_mm: np.ndarray, step_mm: float, min_frames: int, files: tuple[str, str],
            bounds: InputBounds) -> None:
    """The kept frames: at least ``min_frames`` of them; z (eq. 4) strictly increasing; their mean z
    step per frame number within a factor ``max_step_ratio`` of the trolley's ``step_mm``."""
    ffile, meta_file = files
    if frame.size < min_frames:
        raise RunFormatError(f"{frame.size} usable frame(s); a run needs at least {min_frames} "
                             "(straightness needs a chord and a frame between)", file=ffile, field="frame")
    dz = np.diff(z_mm)
    bad = np.flatnonzero(~(dz > 0))
    if bad.size:
        k = bad[0]
        raise RunFormatError(f"z_mm (eq. 4: range_mm + range_offset_mm + reflector_to_laser_plane_mm) must increase "
                             f"frame to frame: frame {int(frame[k])} at {z_mm[k]:.6g} mm, frame {int(frame[k + 1])} at "
                             f"{z_mm[k + 1]:.6g} mm ({bad.size} such step(s))", file=ffile, field="range_mm")
    if frame.size < 2:
        return
    mean_step = float((z_mm[-1] - z_mm[0]) / (frame[-1] - frame[0]))
    r = bounds.max_step_ratio
    if not step_mm / r <= mean_step <= step_mm * r:
        raise RunFormatError(f"{step_mm:g} mm, but the frames advance {mean_step:.6g} mm per frame on average "
                             f"(expected within a factor {r:g})", file=meta_file, field="trolley.step_mm")


def check_spots(frame: np.ndarray, spot_xy_mm: np.ndarray, centre_mm, radius_mm: float, file: str,
                bounds: InputBounds) -> np.ndarray:
    """Spots: NaN where not seen (an infinite one is taken as not seen); a finite spot lies within
    ``max_extent_factor`` profile radii of the profile's centre. Returns the spots with inf -> NaN."""
    spot = np.where(np.isfinite(spot_xy_mm), spot_xy_mm, np.nan)
    far = far_points(spot[:, 0], spot[:, 1], centre_mm, radius_mm, bounds)
    if far.any():
        k = np.flatnonzero(far)
        col = "spot_x_mm" if np.abs(spot[k[0], 0] - centre_mm[0]) >= np.abs(spot[k[0], 1] - centre_mm[1]) else "spot_y_mm"
        raise RunFormatError(f"frame(s) {examples(frame[k])} ({k.size} in all): spot ({spot[k[0], 0]:.6g}, "
                             f"{spot[k[0], 1]:.6g}) mm; expected within {bounds.max_extent_factor * radius_mm:.4g} mm "
                             f"of the bore centre", file=file, field=col)
    return spot


def check_point_counts(frame: np.ndarray, per_frame: np.ndarray, file: str, bounds: InputBounds) -> None:
    """At most ``max_points_per_frame`` points (finite or not) in any frame."""
    big = per_frame > bounds.max_points_per_frame
    if big.any():
        k = np.flatnonzero(big)
        raise RunFormatError(f"frame(s) {examples(frame[k])} ({k.size} in all) have {int(per_frame[k[0]]):,} points; "
                             f"expected at most {bounds.max_points_per_frame:,} a frame", file=file, field="frame")


def check_point_extent(frames_of, x: np.ndarray, y: np.ndarray, profile, box_mm, radius_mm: float,
                       files: tuple[str, str], bounds: InputBounds) -> None:
    """Finite points (x, y mm; ``frames_of(indices)`` gives their frame numbers): their scale fits the
    profile's (else the profile, or the points when they span nothing, are named), and none lies
    beyond ``max_extent_factor`` profile radii of the profile's centre."""
    pfile, prof_file = files
    bad = scale_problem(x, y, box_mm, bounds)
    if bad is not None:
        pts, prof = bad
        if not bounds.min_profile_extent_mm <= pts <= bounds.max_profile_extent_mm:
            raise RunFormatError(f"the points span {pts:.4g} mm (1st-99th percentile), the profile {prof:.4g} mm: "
                                 "expected a real profile's scan", file=pfile, field="x_mm")
        raise RunFormatError(f"the profile '{profile.name}' spans {prof:.4g} mm, the points {pts:.4g} mm "
                             f"(1st-99th percentile): expected the same scale within a factor {bounds.max_scale_ratio:g} "
                             "(a profile in other units, or another launcher's?)", file=prof_file, field="segments")
    centre = profile.centroid
    far = far_points(x, y, centre, radius_mm, bounds)
    if far.any():
        k = np.flatnonzero(far)
        i = k[np.argmax(np.maximum(np.abs(x[k] - centre[0]), np.abs(y[k] - centre[1])))]
        col = "x_mm" if abs(x[i] - centre[0]) >= abs(y[i] - centre[1]) else "y_mm"
        frames = np.unique(frames_of(k))
        raise RunFormatError(f"{k.size} point(s) of frame(s) {examples(frames)} lie beyond "
                             f"{bounds.max_extent_factor * radius_mm:.4g} mm of the bore centre "
                             f"({bounds.max_extent_factor:g} x the profile's radius), up to ({x[i]:.4g}, {y[i]:.4g}) mm",
                             file=pfile, field=col)
