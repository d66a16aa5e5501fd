"""What a real inspection can be: the bounds of plausibility at the door, in one place, and the pure
checks that use them.

The reader (:func:`sensors.runformat.read_run`) refuses a run outside these bounds with a
:class:`~analytics.errors.RunFormatError` naming the file and the field, before anything is stored;
the profile (:meth:`analytics.profile.BoreProfile.from_dict`) refuses degenerate and
self-intersecting contours; the blocking check ``contour_distance`` of :mod:`pipelines.checks`
refuses, after registration, a run whose frames lie far from the design contour. The bounds are
not settings (they are not in the stored configuration): they say what cannot be a real inspection,
with a wide margin around every real one. Each bound and why:

========================================  ==============  ===============================================
bound                                     default         why
========================================  ==============  ===============================================
``max_json_bytes``                        1 MiB           run.json and profile.json are < 10 kB; nothing is
                                                          read from a larger (or non-regular) file
``max_json_depth``                        32              run.json nests 2 deep, a profile 4
``max_parquet_bytes``                     4 GiB           5,000 frames x 4,000 points is ~0.3 GB
``max_frames``                            200,000         5,000 typical; 1 mm steps over 200 m
``max_points``                            100,000,000     5x the largest typical run (20 M points)
``max_points_per_frame``                  20,000          5x the typical 4,000; a frame is padded to its
                                                          block's largest, so this bounds a block too
``min_frames``                            3               usable frames: straightness (eq. 8) needs a chord
                                                          (2 frames) and a frame between to measure anything;
                                                          the common z grid needs 2
``max_shot_count``                        10,000,000      barrels live 10^2-10^4 shots; exact in int64/float
``min_/max_wheelbase_mm``                 10 .. 10,000    the trolley is ~150 mm
``min_/max_step_mm``                      0.1 .. 1,000    6 mm typical; the z grid has (z span / step) nodes
``max_abs_reflector_to_laser_plane_mm``   10,000          85 mm typical
``max_abs_range_offset_mm``               100,000         a 100 m bore at most
``max_abs_range_mm``                      100,000         likewise; every finite range_mm (eq. 4)
``max_step_ratio``                        10              the mean z step of the frames and trolley.step_mm
                                                          agree within this factor (so the z grid has at
                                                          most ~10 nodes a frame)
``max_extent_factor``                     4               every finite point lies within 4 profile radii of
                                                          the profile's centroid (the pose moves it by mm)
``min_/max_scale_ratio``                  1/3 .. 3        the points' extent (1st-99th percentile box)
                                                          against the profile's: a profile in the wrong
                                                          units, or points all at one spot, are refused
``min_/max_profile_extent_mm``            1 .. 10,000     the profile's bounding box (its larger side)
``max_profile_segments``                  256             real profiles have < 50 segments
``min_segment_mm``                        0.001           a segment shorter than 1 um is degenerate
``max_arc_radius_mm``                     100,000         beyond, an arc is a line given with a far centre
``max_frame_median_distance_mm``          3               after registration, the median distance of a
                                                          frame's points to the design contour: 6x the
                                                          example wear limit (0.5 mm); a wrong profile, a
                                                          wrong frame or flipped bits read 10-10^20 mm
========================================  ==============  ===============================================
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["InputBounds", "DEFAULT_BOUNDS", "scale_problem", "far_points", "frame_median_distance_mm"]


@dataclass(frozen=True)
class InputBounds:
    """The bounds of a plausible inspection (see the module docstring for each and why)."""

    max_json_bytes: int = 1 << 20
    max_json_depth: int = 32
    max_parquet_bytes: int = 4 << 30
    max_frames: int = 200_000
    max_points: int = 100_000_000
    max_points_per_frame: int = 20_000
    min_frames: int = 3
    max_shot_count: int = 10_000_000
    min_wheelbase_mm: float = 10.0
    max_wheelbase_mm: float = 10_000.0
    min_step_mm: float = 0.1
    max_step_mm: float = 1000.0
    max_abs_reflector_to_laser_plane_mm: float = 10_000.0
    max_abs_range_offset_mm: float = 100_000.0
    max_abs_range_mm: float = 100_000.0
    max_step_ratio: float = 10.0
    max_extent_factor: float = 4.0
    min_scale_ratio: float = 1.0 / 3.0
    max_scale_ratio: float = 3.0
    min_profile_extent_mm: float = 1.0
    max_profile_extent_mm: float = 10_000.0
    max_profile_segments: int = 256
    min_segment_mm: float = 1e-3
    max_arc_radius_mm: float = 100_000.0
    max_frame_median_distance_mm: float = 3.0

    def __post_init__(self):
        for name, value in vars(self).items():
            if not value > 0:
                raise ValueError(f"InputBounds.{name}: expected a positive bound, got {value!r}")


DEFAULT_BOUNDS = InputBounds()


def scale_problem(x: np.ndarray, y: np.ndarray, profile_box_mm: tuple[float, float],
                  bounds: InputBounds = DEFAULT_BOUNDS) -> tuple[float, float] | None:
    """``(points' extent mm, profile's extent mm)`` when the points' scale does not fit the
    profile's, else None. The extent is the larger side of the box between the 1st and 99th
    percentiles of x and y (so outliers and a few flipped bits do not count), over at most ~100,000
    evenly spread points of finite ``x``, ``y`` (mm)."""
    step = max(1, x.size // 50_000)  # a strided view: at most ~100,000 points, no copy
    xs, ys = np.asarray(x[::step], float), np.asarray(y[::step], float)
    if xs.size == 0:
        return None
    px = np.percentile(xs, [1, 99])
    py = np.percentile(ys, [1, 99])
    pts = float(max(px[1] - px[0], py[1] - py[0]))
    prof = float(max(profile_box_mm))
    if not bounds.min_scale_ratio * prof <= pts <= bounds.max_scale_ratio * prof:
        return pts, prof
    return None


def far_points(x: np.ndarray, y: np.ndarray, centre_mm: tuple[float, float], radius_mm: float,
               bounds: InputBounds = DEFAULT_BOUNDS) -> np.ndarray:
    """Boolean mask of the points (mm) farther than ``max_extent_factor * radius_mm`` from
    ``centre_mm`` along x or y (non-finite points are not far: they are dropped elsewhere)."""
    lim = bounds.max_extent_factor * radius_mm
    with np.errstate(invalid="ignore"):
        # the usual case: four reductions, no mask (a NaN makes min/max NaN and takes the long way)
        if x.size == 0 or (centre_mm[0] - lim <= x.min() and x.max() <= centre_mm[0] + lim
                           and centre_mm[1] - lim <= y.min() and y.max() <= centre_mm[1] + lim):
            return np.zeros(x.size, dtype=bool)
        return (np.abs(x - centre_mm[0]) > lim) | (np.abs(y - centre_mm[1]) > lim)  # NaN compares False


def frame_median_distance_mm(xy: np.ndarray, frame_pos: np.ndarray, n_frames: int, roll_rad: np.ndarray,
                             t_mm: np.ndarray, distance_mm) -> np.ndarray:
    """Median unsigned distance (mm) to the design contour of each frame's points (F,), NaN for a
    frame without points or pose. ``xy`` (N, 2) laser-plane mm of frame positions ``frame_pos``
    (N,), grouped by frame; the pose of each frame maps them to the bore frame
    (``R(roll) @ p + t``); ``distance_mm(points (K, 2)) -> (K,)`` is the signed distance to the
    contour (e.g. ``lambda p: profile.closest(p).distance_mm``)."""
    out = np.full(n_frames, np.nan)
    posed = np.isfinite(roll_rad) & np.isfinite(t_mm).all(axis=1)
    ok = posed[frame_pos]
    if not ok.any():
        return out
    p, f = (xy, frame_pos) if ok.all() else (xy[ok], frame_pos[ok])
    if f.size > 1 and not (f[1:] >= f[:-1]).all():
        order = np.argsort(f, kind="stable")
        p, f = p[order], f[order]
    c, s = np.cos(roll_rad)[f], np.sin(roll_rad)[f]
    bore = np.empty((f.size, 2))
    bore[:, 0] = c * p[:, 0] - s * p[:, 1] + t_mm[f, 0]
    bore[:, 1] = s * p[:, 0] + c * p[:, 1] + t_mm[f, 1]
    d = np.abs(np.asarray(distance_mm(bore), float))
    counts = np.bincount(f, minlength=n_frames)
    starts = np.cumsum(counts) - counts
    m = int(counts.max())
    pad = np.full((n_frames, m), np.inf)  # sorted, the padding goes last: the median is at (k-1)//2, k//2
    pad[f, np.arange(f.size) - starts[f]] = d
    pad.sort(axis=1)
    has = np.flatnonzero(counts)
    k = counts[has]
    out[has] = 0.5 * (pad[has, (k - 1) // 2] + pad[has, k // 2])
    return out
