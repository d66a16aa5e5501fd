"""Bore height (rail to rail) and width (insulator to insulator): figures that do not need the pose.

A measure pairs two opposite surfaces A and B of the design contour, a *parameter* axis along which
positions are laid and a *measured* axis across the bore (:data:`MEASURES`):

- ``height``: upper rail (A) against lower rail (B), positions along x, measured along y;
- ``width``: right insulator (A) against left insulator (B), positions along y, measured along x.

For each surface the design contour gives its measured coordinate as a function of the parameter,
``c_A(p)`` (mm, sampled and interpolated; only where the surface's slope ``|dc/dp|`` is at most
``max_slope``, so that a rail's fillet or a corner is left out). A registered point ``(p_i, c_i)``
(bore frame, mm) whose closest design segment is of A has the offset ``d_i = c_i - c_A(p_i)`` (mm);
within a position bin ``k`` (``bin_mm`` wide along p, centre ``p_k``) of frame f, A's offset is the
trimmed mean of its points' offsets,

    D_A(f, k) = mean{ d_i : |d_i - med_i d| <= max(trim_sigma * sigma_A, trim_floor_um) },

with ``sigma_A`` the interquartile range of the offsets / 1.349 (a glint, 0.3-4 mm off, is dropped;
the trimmed mean keeps the efficiency of a mean, which the plain median of ~8 points loses). Then

    size_mm(f, k)      = design_mm(k) + sign * (D_A - D_B)
    design_mm(k)       = sign * (c_A(p_k) - c_B(p_k))
    size_dev_um(f, k)  = 1000 * sign * (D_A - D_B)

with ``sign`` = +1 or -1 making the design size positive: wear opens the bore (``size_dev_um`` > 0),
a deposit or a foreign body closes it (< 0).

**Why the pose hardly matters.** A shift of the frame along the measured axis (``ty`` for the height)
moves both surfaces' points equally and cancels in ``D_A - D_B``. A small roll error ``e`` moves a
point by ``(-e c, e p)``; both rails see the same change ``e (p + c_A' c_A)`` of their offset at the
same p (the contour is symmetric about the axis between them), so it cancels to first order. A shift
``e`` along the parameter axis changes the size by ``(c_A' - c_B') e``: the size's own change along p,
under 1 um per um at the rail edges of the standard profile. So the figure is as good as the points'
noise and the registration's ``tx`` (resp. ``ty``) and roll, not its ``ty`` (resp. ``tx``).

**Support.** A cell needs ``min_points_per_bin`` points on each side; ``n_points`` counts both
sides, ``spread_um`` is the larger of the two sides' spreads: above ``max_spread_um`` a side holds
two surfaces (a body's edge) and the cell is ``trusted = False``. ``noise_um`` is the standard
uncertainty the point noise gives: ``1000 sqrt(sigma_A^2 / n_A + sigma_B^2 / n_B)``. A cell is an
``event`` when a deviation grid cell under either side's bin is one (:func:`flag_size_events`): a
foreign body or a deposit lump is reported as an event, and left out of :func:`size_summary`.

Vectorised over frames (``chunk_frames`` at a time); the closest points are
:meth:`BoreProfile.closest` (``engine``). Units: mm for positions and sizes, um for deviations.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ._kernels import ENGINES
from .bins import ContourBins
from .errors import ConfigError
from .frames import PaddedFrames, RaggedFrames, apply_pose, block_bounds
from .profile import BoreProfile
from .registration_types import RegistrationResult

__all__ = ["MEASURES", "SIZE_METRICS", "SizeConfig", "SizeLayout", "BoreSize", "SizeSummary", "size_layout", "bore_size",
           "flag_size_events", "size_summary"]

#: (measure, surface A, surface B, parameter axis): positions along the parameter axis (0 = x,
#: 1 = y), the size measured along the other one.
MEASURES = (("height", "upper_rail", "lower_rail", 0), ("width", "right_insulator", "left_insulator", 1))
IQR_TO_SIGMA = 1.3489795003921634  # the interquartile range of a unit normal


@dataclass(frozen=True)
class SizeConfig:
    """Bore size settings (module docstring)."""

    bin_mm: float = 1.0
    min_points_per_bin: int = 3
    trim_sigma: float = 3.0
    trim_floor_um: float = 30.0
    max_spread_um: float = 100.0
    max_slope: float = 1.0
    edge_margin_mm: float = 0.5
    sample_mm: float = 0.01
    chunk_frames: int = 256
    engine: str = "numba"

    def __post_init__(self):
        for name in ("bin_mm", "trim_sigma", "trim_floor_um", "max_spread_um", "max_slope", "sample_mm"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"expected a positive value, got {getattr(self, name)}", field=f"size.{name}")
        if self.edge_margin_mm < 0:
            raise ConfigError(f"expected 0 or more, got {self.edge_margin_mm}", field="size.edge_margin_mm")
        if self.min_points_per_bin < 1:
            raise ConfigError(f"expected at least 1, got {self.min_points_per_bin}", field="size.min_points_per_bin")
        if self.chunk_frames < 1:
            raise ConfigError(f"expected at least 1, got {self.chunk_frames}", field="size.chunk_frames")
        if self.engine not in ENGINES:
            raise ConfigError(f"expected 'numba' or 'numpy', got {self.engine!r}", field="size.engine")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class _Surface:
    region: str
    segments: np.ndarray   # design segments of the region
    p_mm: np.ndarray       # samples of the usable part, sorted by p
    c_mm: np.ndarray
    s_mm: np.ndarray

    def c_at(self, p):
        return np.interp(p, self.p_mm, self.c_mm)

    def s_at(self, p):
        return np.interp(p, self.p_mm, self.s_mm)


@dataclass(frozen=True)
class SizeLayout:
    """The positions of every measure, P of them in all (measures one after the other).

    ``measure`` (P,) index into ``measures``; ``position_mm`` (P,) the bin centre along the
    parameter axis; ``s_mm`` / ``s_opposite_mm`` (P,) the contour coordinate of surface A's / B's
    design point there; ``design_mm`` (P,) the design size; ``sign`` (M,) per measure;
    ``bin_mm``."""

    measures: tuple[str, ...]
    regions: tuple[tuple[str, str], ...]
    axis: tuple[int, ...]
    sign: np.ndarray
    measure: np.ndarray
    position_mm: np.ndarray
    s_mm: np.ndarray
    s_opposite_mm: np.ndarray
    design_mm: np.ndarray
    first: np.ndarray        # (M,) first position of each measure
    lo_mm: np.ndarray        # (M,) lower edge of each measure's first bin
    n_bins: np.ndarray       # (M,)
    bin_mm: float
    surfaces: tuple = ()     # ((_Surface A, _Surface B), ...) per measure

    @property
    def n_positions(self) -> int:
        return int(self.position_mm.size)


def _surface(profile: BoreProfile, region: str, axis: int, config: SizeConfig) -> _Surface | None:
    segs = np.flatnonzero([s.region == region for s in profile.segments])
    if segs.size == 0:
        return None
    s = np.concatenate([np.arange(profile.segments[i].s0_mm, profile.segments[i].s1_mm, config.sample_mm)
                        for i in segs])
    pts, _ = profile.point_at(s)
    p, c = pts[:, axis], pts[:, 1 - axis]
    order = np.argsort(p, kind="stable")
    p, c, s = p[order], c[order], s[order]
    slope = np.abs(np.gradient(c, p, edge_order=1)) if p.size > 2 else np.full(p.size, np.inf)
    ok = np.isfinite(slope) & (slope <= config.max_slope) & (np.diff(p, prepend=-np.inf) > 1e-9)
    if ok.sum() < 2:
        return None
    return _Surface(region, segs, p[ok], c[ok], s[ok])


def size_layout(profile: BoreProfile, config: SizeConfig = SizeConfig()) -> SizeLayout:
    """Where the sizes are measured on ``profile``: every measure of :data:`MEASURES` whose two
    surfaces exist, its bins over the span both surfaces share (``edge_margin_mm`` inside it)."""
    names, regions, axes, signs, surfaces = [], [], [], [], []
    parts = []
    first, lo_all, nb_all = [], [], []
    for name, ra, rb, axis in MEASURES:
        a, b = _surface(profile, ra, axis, config), _surface(profile, rb, axis, config)
        if a is None or b is None:
            continue
        lo = max(a.p_mm[0], b.p_mm[0]) + config.edge_margin_mm
        hi = min(a.p_mm[-1], b.p_mm[-1]) - config.edge_margin_mm
        n = int(np.floor((hi - lo) / config.bin_mm + 1e-9))
        if n < 1:
            continue
        start = 0.5 * (lo + hi) - 0.5 * n * config.bin_mm
        centres = start + config.bin_mm * (np.arange(n) + 0.5)
        design = a.c_at(centres) - b.c_at(centres)
        sign = 1.0 if np.mean(design) >= 0 else -1.0
        m = len(names)
        names.append(name)
        regions.append((ra, rb))
        axes.append(axis)
        signs.append(sign)
        surfaces.append((a, b))
        first.append(sum(p[0].size for p in parts))
        lo_all.append(start)
        nb_all.append(n)
        parts.append((np.full(n, m), centres, a.s_at(centres), b.s_at(centres), sign * design))
    cat = [np.concatenate([p[i] for p in parts]) if parts else np.zeros(0) for i in range(5)]
    return SizeLayout(tuple(names), tuple(regions), tuple(axes), np.array(signs, float), cat[0].astype(np.int64),
                      cat[1], cat[2], cat[3], cat[4], np.array(first, np.int64), np.array(lo_all, float),
                      np.array(nb_all, np.int64), float(config.bin_mm), tuple(surfaces))


@dataclass(frozen=True)
class BoreSize:
    """Sparse (frame, position) cells of the run's sizes, K of them.

    ``frame_pos`` (K,) position of the frame in the run; ``position`` (K,) index into ``layout``;
    ``size_mm`` (K,) the measured size, ``size_dev_um`` (K,) its difference from the design;
    ``n_points`` (K,) points on both sides, ``spread_um`` (K,) the larger side's spread,
    ``noise_um`` (K,) standard uncertainty from the point noise, ``trusted`` (K,) and ``event``
    (K,) (module docstring); ``n_frames`` the run's frame count."""

    layout: SizeLayout
    frame_pos: np.ndarray
    position: np.ndarray
    size_mm: np.ndarray
    size_dev_um: np.ndarray
    n_points: np.ndarray
    spread_um: np.ndarray
    noise_um: np.ndarray
    trusted: np.ndarray
    event: np.ndarray
    n_frames: int

    @property
    def measure(self) -> np.ndarray:
        return self.layout.measure[self.position]

    @property
    def position_mm(self) -> np.ndarray:
        return self.layout.position_mm[self.position]

    @property
    def design_mm(self) -> np.ndarray:
        return self.layout.design_mm[self.position]

    @property
    def usable(self) -> np.ndarray:
        return self.trusted & ~self.event

    def dense(self, values: np.ndarray | None = None, where: np.ndarray | None = None) -> np.ndarray:
        """(F, P) array of ``values`` (default size_dev_um), NaN where there is no cell (or ``where``
        is False)."""
        out = np.full((self.n_frames, self.layout.n_positions), np.nan)
        v = self.size_dev_um if values is None else np.asarray(values)
        m = np.ones(self.frame_pos.size, bool) if where is None else np.asarray(where, bool)
        out[self.frame_pos[m], self.position[m]] = v[m]
        return out


def _side_stats(key: np.ndarray, d_um: np.ndarray, config: SizeConfig):
    """Per key (one sort of the points by key, then offset): trimmed mean (um), count kept, spread
    (um, the interquartile range / 1.349)."""
    if key.size == 0:
        z = np.zeros(0)
        return np.zeros(0, np.int64), z, np.zeros(0, np.int64), z
    # keys are whole numbers and |d| < 5e4 um after the clip (50 mm: never a median): one float sort
    order = np.argsort(key * 1e5 + np.clip(d_um, -4.9e4, 4.9e4), kind="stable")
    k, v = key[order], d_um[order]
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    count = np.diff(np.r_[start, k.size])
    grp = np.repeat(np.arange(start.size), count)

    def quantile(q):
        pos = start + q * (count - 1)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, start + count - 1)
        return v[lo] + (pos - lo) * (v[hi] - v[lo])

    med = quantile(0.5)
    spread = (quantile(0.75) - quantile(0.25)) / IQR_TO_SIGMA
    keep = np.abs(v - med[grp]) <= np.maximum(config.trim_sigma * spread[grp], config.trim_floor_um)
    n = np.bincount(grp[keep], minlength=start.size)
    total = np.bincount(grp[keep], weights=v[keep], minlength=start.size)
    return k[start], total / np.maximum(n, 1), n, spread


def bore_size(frames: PaddedFrames | RaggedFrames, registration: RegistrationResult, profile: BoreProfile,
              config: SizeConfig = SizeConfig()) -> BoreSize:
    """The bore's height and width per frame and position (module docstring) of the registered
    points of every frame; frames without a pose are left out."""
    if registration.n_frames != frames.n_frames:
        raise ValueError(f"registration has {registration.n_frames} frames, the points {frames.n_frames}")
    lay = size_layout(profile, config)
    npos = max(lay.n_positions, 1)
    seg_side = np.full((len(lay.measures), len(profile.segments)), -1, np.int64)  # 0: A, 1: B
    for m, (a, b) in enumerate(lay.surfaces):
        seg_side[m, a.segments] = 0
        seg_side[m, b.segments] = 1
    out = []
    ok_rows = np.flatnonzero(registration.registered)
    # blocks bounded by points, not only by frames (analytics.frames.block_bounds): one big frame
    # among many must not pad a whole block to its size
    for start, stop in block_bounds(np.asarray(frames.counts)[ok_rows], config.chunk_frames):
        rows = ok_rows[start:stop]
        sub = frames.subset(rows)
        cur = apply_pose(sub.xy, registration.roll_rad[rows], registration.t_mm[rows])[sub.mask]
        fpos = np.broadcast_to(rows[:, None], sub.mask.shape)[sub.mask].astype(np.int64)
        seg = profile.closest(cur, config.engine).segment
        for m, ((a, b), axis) in enumerate(zip(lay.surfaces, lay.axis)):
            side = seg_side[m, seg]
            stats = []
            for j, surf in enumerate((a, b)):
                sel = side == j
                p, c = cur[sel, axis], cur[sel, 1 - axis]
                inside = (p >= surf.p_mm[0]) & (p <= surf.p_mm[-1])
                k = np.floor((p - lay.lo_mm[m]) / lay.bin_mm).astype(np.int64)
                inside &= (k >= 0) & (k < lay.n_bins[m])
                d_um = 1000.0 * (c[inside] - surf.c_at(p[inside]))
                key = fpos[sel][inside] * npos + lay.first[m] + k[inside]
                stats.append(_side_stats(key, d_um, config))
            (ka, va, na, sa), (kb, vb, nb, sb) = stats
            common, ia, ib = np.intersect1d(ka, kb, assume_unique=True, return_indices=True)
            enough = (na[ia] >= config.min_points_per_bin) & (nb[ib] >= config.min_points_per_bin)
            common, ia, ib = common[enough], ia[enough], ib[enough]
            dev = lay.sign[m] * (va[ia] - vb[ib])
            noise = np.sqrt(sa[ia] ** 2 / na[ia] + sb[ib] ** 2 / nb[ib])
            out.append((common, dev, na[ia] + nb[ib], np.maximum(sa[ia], sb[ib]), noise))
    if out:
        key, dev, n, spread, noise = (np.concatenate([o[i] for o in out]) for i in range(5))
    else:
        key, dev, spread, noise = np.zeros(0, np.int64), np.zeros(0), np.zeros(0), np.zeros(0)
        n = np.zeros(0, np.int64)
    order = np.argsort(key, kind="stable")
    key, dev, n, spread, noise = key[order], dev[order], n[order], spread[order], noise[order]
    fpos, pos = key // npos, key % npos
    size = lay.design_mm[pos] + 1e-3 * dev if pos.size else np.zeros(0)
    return BoreSize(lay, fpos.astype(np.int64), pos.astype(np.int64), size, dev, n.astype(np.int64), spread,
                    noise, spread <= config.max_spread_um, np.zeros(key.size, bool), frames.n_frames)


def flag_size_events(size: BoreSize, profile: BoreProfile, grid) -> BoreSize:
    """``size`` with ``event`` set where a deviation grid cell (``analytics.deviation.DeviationGrid``)
    under either side's bin (its design point and half a bin either way along the contour), in the
    same frame, is part of an event."""
    if size.frame_pos.size == 0 or grid.frame_pos.size == 0 or not grid.event.any():
        return size
    lay = size.layout
    bins: ContourBins = grid.bins
    event = grid.dense(grid.event.astype(float)) > 0.5
    hit = np.zeros(size.frame_pos.size, bool)
    for s_col in (lay.s_mm, lay.s_opposite_mm):
        for off in (-0.5 * lay.bin_mm, 0.0, 0.5 * lay.bin_mm):
            b = bins.index_of_s(s_col + off)[size.position]
            hit |= event[size.frame_pos, b]
    return BoreSize(**{**size.__dict__, "event": hit})


@dataclass(frozen=True)
class SizeSummary:
    """Per measure over a run's usable cells (trusted, not events): arrays (M,) aligned with
    ``measure``. ``mean_mm`` / ``design_mm`` the mean measured / design size; ``mean_dev_um``,
    ``p05_dev_um``, ``p50_dev_um``, ``p95_dev_um``, ``min_dev_um``, ``max_dev_um`` of
    ``size_dev_um``; ``n_cells``; ``max_cell`` / ``min_cell`` (M,) the index (into the
    :class:`BoreSize` cells) of the cell with the largest / smallest ``size_dev_um``: where it is."""

    measure: tuple[str, ...]
    mean_mm: np.ndarray
    design_mm: np.ndarray
    mean_dev_um: np.ndarray
    p05_dev_um: np.ndarray
    p50_dev_um: np.ndarray
    p95_dev_um: np.ndarray
    min_dev_um: np.ndarray
    max_dev_um: np.ndarray
    n_cells: np.ndarray
    max_cell: np.ndarray
    min_cell: np.ndarray


#: The fleet's metrics of a run's sizes (region ``bore``), from its :class:`SizeSummary`: the
#: bore opened by wear (``p95_dev_um``), its mean, and closed by deposits (``p05_dev_um``), in um.
SIZE_METRICS = {f"{m}_{name}": (m, col) for m in ("height", "width")
                for name, col in (("change_um", "p95_dev_um"), ("mean_change_um", "mean_dev_um"),
                                  ("p05_change_um", "p05_dev_um"))}


def size_summary(size: BoreSize) -> SizeSummary:
    """:class:`SizeSummary` of ``size``; measures without a usable cell are left out."""
    names, stats = [], []
    use = np.flatnonzero(size.usable)
    meas = size.measure[use]
    for m, name in enumerate(size.layout.measures):
        cells = use[meas == m]
        if not cells.size:
            continue
        dev = size.size_dev_um[cells]
        p05, p50, p95 = np.percentile(dev, [5, 50, 95])
        names.append(name)
        stats.append((size.size_mm[cells].mean(), size.design_mm[cells].mean(), dev.mean(), p05, p50, p95,
                      dev.min(), dev.max(), dev.size, cells[np.argmax(dev)], cells[np.argmin(dev)]))
    a = np.array(stats, float).reshape(-1, 11)
    return SizeSummary(tuple(names), *(a[:, i] for i in range(8)), *(a[:, i].astype(np.int64) for i in (8, 9, 10)))
