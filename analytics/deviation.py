"""Surface deviation grid and region summaries.

Each registered point's deviation is its signed distance to the design contour, positive outside
(wear, ablation), negative inside (deposit, foreign body). The grid holds, per frame and contour
bin of ``bin_mm`` (default 1 mm), the **median** deviation of the points whose contour coordinate
``s_mm`` falls in the bin, trimming nothing: a 5 mm foreign body shows as about -5000 um. A cell
needs ``min_points_per_bin`` points (default 3; a median of one or two points is one specular
reflection away from a false reading, and such cells occur only at the edge of an occluded sector)
and is otherwise left empty. Bins are
``[k * bin_mm, (k + 1) * bin_mm)``; the last one ends at the perimeter and may be shorter. A bin's
``s_mm`` is its centre and its region is the region at that centre.

:func:`deviation_grid` dispatches on ``config.engine`` between :func:`deviation_grid_compiled`
(:mod:`analytics._kernels.grid`, parallel over frames) and the NumPy reference
:func:`deviation_grid_reference`: same signature, same :class:`DeviationGrid`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ._kernels import ENGINES, by_engine, load
from .errors import ConfigError
from .frames import PaddedFrames, RaggedFrames, apply_pose, block_bounds
from .profile import BoreProfile
from .registration_types import RegistrationResult

__all__ = ["DeviationConfig", "ContourBins", "DeviationGrid", "RegionSummary", "deviation_grid",
           "deviation_grid_compiled", "deviation_grid_reference", "point_deviation", "group_median", "region_summary"]


@dataclass(frozen=True)
class DeviationConfig:
    """Deviation grid settings."""

    bin_mm: float = 1.0
    min_points_per_bin: int = 3
    chunk_frames: int = 256
    engine: str = "numba"

    def __post_init__(self):
        if not self.bin_mm > 0:
            raise ConfigError(f"expected a positive bin width in mm, got {self.bin_mm}", field="deviation.bin_mm")
        if self.engine not in ENGINES:
            raise ConfigError(f"expected 'numba' or 'numpy', got {self.engine!r}", field="deviation.engine")
        if self.min_points_per_bin < 1:
            raise ConfigError(f"expected at least 1, got {self.min_points_per_bin}",
                              field="deviation.min_points_per_bin")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class ContourBins:
    """Bins along the contour: ``centres_mm`` (B,), ``region`` (B,) index into ``regions``,
    ``junction_distance_mm`` (B,) from the bin centre to the nearest segment junction."""

    bin_mm: float
    centres_mm: np.ndarray
    region: np.ndarray
    regions: tuple[str, ...]
    junction_distance_mm: np.ndarray

    @property
    def n_bins(self) -> int:
        return int(self.centres_mm.size)

    @classmethod
    def for_profile(cls, profile: BoreProfile, bin_mm: float = 1.0) -> "ContourBins":
        n = int(np.ceil(profile.perimeter_mm / bin_mm - 1e-9))
        lo = np.arange(n) * bin_mm
        hi = np.minimum(lo + bin_mm, profile.perimeter_mm)
        centres = 0.5 * (lo + hi)
        region = profile.segment_region[profile.segment_at(centres)]
        return cls(float(bin_mm), centres, region, profile.regions, profile.distance_to_junction_mm(centres))

    def index(self, s_mm: np.ndarray) -> np.ndarray:
        return np.minimum((np.asarray(s_mm) / self.bin_mm).astype(np.int64), self.n_bins - 1)


@dataclass(frozen=True)
class DeviationGrid:
    """Sparse grid of K non-empty (frame, bin) cells.

    ``frame_pos`` (K,) position of the frame in the run, ``bin`` (K,), ``deviation_um`` (K,) median
    signed deviation, ``n_points`` (K,) points in the cell; ``bins`` describes the contour bins and
    ``n_frames`` the run's frame count."""

    frame_pos: np.ndarray
    bin: np.ndarray
    deviation_um: np.ndarray
    n_points: np.ndarray
    bins: ContourBins
    n_frames: int

    @property
    def s_mm(self) -> np.ndarray:
        return self.bins.centres_mm[self.bin]

    @property
    def region(self) -> np.ndarray:
        """Region index of each cell (K,)."""
        return self.bins.region[self.bin]

    def dense(self) -> np.ndarray:
        """(F, B) array of deviation_um with NaN for empty cells."""
        out = np.full((self.n_frames, self.bins.n_bins), np.nan)
        out[self.frame_pos, self.bin] = self.deviation_um
        return out

    def coverage(self) -> np.ndarray:
        """Fraction of contour bins with data, per frame (F,)."""
        return np.bincount(self.frame_pos, minlength=self.n_frames) / self.bins.n_bins


def group_median(key: np.ndarray, values: np.ndarray):
    """Median of ``values`` per distinct ``key`` (both (N,)). Returns keys (K,), medians (K,), counts (K,)."""
    order = np.lexsort((values, key))
    k, v = key[order], values[order]
    uniq, start, count = np.unique(k, return_index=True, return_counts=True)
    lo = start + (count - 1) // 2
    hi = start + count // 2
    return uniq, 0.5 * (v[lo] + v[hi]), count


def point_deviation(profile: BoreProfile, xy_bore: np.ndarray, engine: str = "numba"):
    """Signed deviation (um) and contour coordinate (mm) of registered points (N, 2)."""
    c = profile.closest(xy_bore, engine)
    return 1000.0 * c.distance_mm, c.s_mm


def deviation_grid(frames: PaddedFrames | RaggedFrames, registration: RegistrationResult, profile: BoreProfile,
                   config: DeviationConfig = DeviationConfig()) -> DeviationGrid:
    """Median signed deviation per frame and contour bin of the registered points of every frame.

    ``frames`` (F frames, laser-plane mm) and ``registration`` (F poses). Frames without a pose are
    left out. ``config.engine`` picks the compiled kernel (parallel over frames) or the NumPy
    reference (processed in chunks of ``config.chunk_frames``)."""
    if registration.n_frames != frames.n_frames:
        raise ValueError(f"registration has {registration.n_frames} frames, the points {frames.n_frames}")
    run = by_engine(config.engine, deviation_grid_compiled, deviation_grid_reference, "deviation.engine")
    return run(frames, registration, profile, config)


def deviation_grid_compiled(frames: PaddedFrames | RaggedFrames, registration: RegistrationResult, profile: BoreProfile,
                            config: DeviationConfig = DeviationConfig()) -> DeviationGrid:
    """:func:`deviation_grid` by the compiled kernel (:func:`analytics._kernels.grid.grid_batch`)."""
    bins = ContourBins.for_profile(profile, config.bin_mm)
    roll, t = np.ascontiguousarray(registration.roll_rad, float), np.ascontiguousarray(registration.t_mm)
    # packed frames: blocks padded to their own largest frame; the kernel's (F, ...) outputs are joined
    blocks = [(0, frames.n_frames)] if isinstance(frames, PaddedFrames) else block_bounds(frames.counts,
                                                                                         config.chunk_frames)
    outs = []
    for start, stop in blocks:
        sub = frames.chunk(start, stop)
        outs.append(load("grid").grid_batch(np.ascontiguousarray(sub.xy), sub.counts.astype(np.int64),
                                            roll[start:stop], t[start:stop], profile.segment_table,
                                            profile.perimeter_mm, float(config.bin_mm), bins.n_bins))
    med, cnt = (np.concatenate(o) for o in zip(*outs)) if outs else \
        (np.zeros((0, bins.n_bins)), np.zeros((0, bins.n_bins), np.int64))
    fpos, b = np.nonzero(cnt >= config.min_points_per_bin)
    return DeviationGrid(fpos.astype(np.int64), b.astype(np.int64), med[fpos, b], cnt[fpos, b], bins,
                         frames.n_frames)


def deviation_grid_reference(frames: PaddedFrames | RaggedFrames, registration: RegistrationResult, profile: BoreProfile,
                             config: DeviationConfig = DeviationConfig()) -> DeviationGrid:
    """NumPy reference of :func:`deviation_grid`: points of ``config.chunk_frames`` frames at a time,
    closest points by :meth:`BoreProfile.closest_reference`, medians by :func:`group_median`."""
    bins = ContourBins.for_profile(profile, config.bin_mm)
    parts = []
    ok_rows = np.flatnonzero(registration.registered)
    for start in range(0, ok_rows.size, config.chunk_frames):
        rows = ok_rows[start:start + config.chunk_frames]
        sub = frames.subset(rows)
        cur = apply_pose(sub.xy, registration.roll_rad[rows], registration.t_mm[rows])
        dev_um, s = point_deviation(profile, cur[sub.mask], engine="numpy")
        fpos = np.broadcast_to(rows[:, None], sub.mask.shape)[sub.mask]
        key = fpos.astype(np.int64) * bins.n_bins + bins.index(s)
        parts.append(group_median(key, dev_um))
    if parts:
        keys = np.concatenate([p[0] for p in parts])
        med = np.concatenate([p[1] for p in parts])
        cnt = np.concatenate([p[2] for p in parts])
    else:
        keys, med, cnt = np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)
    enough = cnt >= config.min_points_per_bin
    keys, med, cnt = keys[enough], med[enough], cnt[enough]
    return DeviationGrid(keys // bins.n_bins, keys % bins.n_bins, med, cnt, bins, frames.n_frames)


@dataclass(frozen=True)
class RegionSummary:
    """Summary of the grid cells of each region over a run: arrays (R,) aligned with ``region``."""

    region: tuple[str, ...]
    mean_um: np.ndarray
    p01_um: np.ndarray
    p99_um: np.ndarray
    min_um: np.ndarray
    max_um: np.ndarray
    n_cells: np.ndarray


def region_summary(grid: DeviationGrid) -> RegionSummary:
    """Mean, 1st and 99th percentile, minimum and maximum of the deviation cells per region.

    Regions without any cell are left out."""
    names, stats = [], []
    reg = grid.region
    for i, name in enumerate(grid.bins.regions):
        v = grid.deviation_um[reg == i]
        if v.size == 0:
            continue
        p01, p99 = np.percentile(v, [1, 99])
        names.append(name)
        stats.append((v.mean(), p01, p99, v.min(), v.max(), v.size))
    a = np.array(stats, dtype=float).reshape(-1, 6)
    return RegionSummary(tuple(names), a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5].astype(np.int64))
