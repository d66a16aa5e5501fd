"""Surface deviation grid and region summaries.

Each registered point's deviation is its signed distance to the design contour, positive outside
(wear, ablation), negative inside (deposit, foreign body). The grid holds, per frame and contour
bin (:class:`analytics.bins.ContourBins`: laid per segment, ``bin_mm`` wide, default 1 mm, none
across a junction), the **median** deviation of the bin's points, after dropping **glints** only.

**Glints.** A specular reflection is a single point far from the surface: the frame's points are put
in contour order and a point is a glint when it has neighbours within ``glint_reach_mm`` along the
contour (the ``glint_neighbours`` nearest on each side) and none of them is within ``glint_um`` of
its deviation. A deposit or a foreign body is a continuous surface of many points, each of which
agrees with its neighbours on that surface (also at the body's edge, with its neighbours on the
body side), so it is kept: a 5 mm body still reads about -5000 um. With 8-10 um point noise two
neighbours differ by more than 100 um with probability ~1e-12; the simulated glints are 0.3-4 mm.
Before this, cells of 3-4 points with two glints read e.g. -814.8 um where the truth was -0.1.

**Support.** Each cell carries ``n_points`` (points kept) and ``spread_um`` (1.4826 x the median
absolute deviation of its points about its median: the point noise plus the surface's slope across
the bin, ~10 um here). A cell needs ``min_points_per_bin`` points (default 3), else it is left
empty; a cell whose spread exceeds ``max_spread_um`` holds two surfaces (a body's edge, a step) and
its median means neither: it is stored with ``trusted = False``, and nothing downstream (region
summaries, events, findings, wear-rate map) uses it.

:func:`deviation_grid` dispatches on ``config.engine`` between :func:`deviation_grid_compiled`
(:mod:`analytics._kernels.grid`, parallel over frames) and the NumPy reference
:func:`deviation_grid_reference`: same signature, same :class:`DeviationGrid`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ._kernels import ENGINES, by_engine, load
from .bins import ContourBins
from .errors import ConfigError
from .frames import PaddedFrames, RaggedFrames, apply_pose, block_bounds
from .profile import BoreProfile
from .registration_types import RegistrationResult

__all__ = ["DeviationConfig", "ContourBins", "DeviationGrid", "RegionSummary", "deviation_grid",
           "deviation_grid_compiled", "deviation_grid_reference", "point_deviation", "group_median", "region_summary",
           "MAD_TO_SIGMA"]

MAD_TO_SIGMA = 1.482602218505602  # 1 / Phi^-1(3/4) (the kernel's constant too)


@dataclass(frozen=True)
class DeviationConfig:
    """Deviation grid settings (see the module docstring)."""

    bin_mm: float = 1.0
    min_points_per_bin: int = 3
    glint_um: float = 100.0
    glint_reach_mm: float = 1.0
    glint_neighbours: int = 2
    max_spread_um: float = 100.0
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
        for name in ("glint_um", "glint_reach_mm", "max_spread_um"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"expected a positive value, got {getattr(self, name)}", field=f"deviation.{name}")
        if self.glint_neighbours < 1:
            raise ConfigError(f"expected at least 1, got {self.glint_neighbours}", field="deviation.glint_neighbours")

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class DeviationGrid:
    """Sparse grid of K non-empty (frame, bin) cells.

    ``frame_pos`` (K,) position of the frame in the run, ``bin`` (K,), ``deviation_um`` (K,) median
    signed deviation, ``n_points`` (K,) points kept in the cell, ``spread_um`` (K,) their spread,
    ``trusted`` (K,) spread within ``max_spread_um``, ``event`` (K,) part of an event (a local
    feature far beyond its region's level, :mod:`analytics.events`; all False until flagged);
    ``n_glints`` (F,) glints dropped per frame; ``bins`` describes the contour bins and ``n_frames``
    the run's frame count; ``uncertainty`` the cells' :class:`analytics.uncertainty.CellUncertainty`
    (None until :func:`analytics.uncertainty.with_uncertainty` adds it), whose ``u95_um`` (K,) is each
    cell's 95 % uncertainty (NaN when the registration states no pose uncertainty)."""

    frame_pos: np.ndarray
    bin: np.ndarray
    deviation_um: np.ndarray
    n_points: np.ndarray
    bins: ContourBins
    n_frames: int
    spread_um: np.ndarray = None
    trusted: np.ndarray = None
    event: np.ndarray = None
    n_glints: np.ndarray = None
    uncertainty: object = None

    def __post_init__(self):
        k = self.frame_pos.size
        defaults = {"spread_um": np.zeros(k), "trusted": np.ones(k, bool), "event": np.zeros(k, bool),
                    "n_glints": np.zeros(self.n_frames, np.int64)}
        for name, value in defaults.items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)

    @property
    def s_mm(self) -> np.ndarray:
        return self.bins.centres_mm[self.bin]

    @property
    def u95_um(self) -> np.ndarray:
        """Each cell's 95 % uncertainty (K,), NaN where not known."""
        return np.full(self.frame_pos.size, np.nan) if self.uncertainty is None else self.uncertainty.u95_um

    @property
    def segment(self) -> np.ndarray:
        """Design segment of each cell (K,)."""
        return self.bins.segment[self.bin]

    @property
    def region(self) -> np.ndarray:
        """Region index of each cell (K,)."""
        return self.bins.region[self.bin]

    @property
    def usable(self) -> np.ndarray:
        """Cells the wear statistics use (K,): trusted and not part of an event."""
        return self.trusted & ~self.event

    def dense(self, values: np.ndarray | None = None, where: np.ndarray | None = None) -> np.ndarray:
        """(F, B) array of ``values`` (default deviation_um) with NaN for empty cells (and where
        ``where`` (K,) is False)."""
        out = np.full((self.n_frames, self.bins.n_bins), np.nan)
        v = self.deviation_um if values is None else values
        if where is None:
            out[self.frame_pos, self.bin] = v
        else:
            out[self.frame_pos[where], self.bin[where]] = np.asarray(v)[where]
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
    """Median signed deviation per frame and contour bin of the registered points of every frame,
    glints dropped, with each cell's support (``n_points``, ``spread_um``, ``trusted``).

    ``frames`` (F frames, laser-plane mm) and ``registration`` (F poses). Frames without a pose are
    left out. ``config.engine`` picks the compiled kernel (parallel over frames) or the NumPy
    reference (processed in chunks of ``config.chunk_frames``)."""
    if registration.n_frames != frames.n_frames:
        raise ValueError(f"registration has {registration.n_frames} frames, the points {frames.n_frames}")
    run = by_engine(config.engine, deviation_grid_compiled, deviation_grid_reference, "deviation.engine")
    return run(frames, registration, profile, config)


def _grid(fpos, b, med, cnt, spread, glints, bins, n_frames, config) -> DeviationGrid:
    return DeviationGrid(fpos.astype(np.int64), b.astype(np.int64), med, cnt.astype(np.int64), bins, n_frames,
                         spread_um=spread, trusted=spread <= config.max_spread_um,
                         n_glints=glints.astype(np.int64))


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
        outs.append(load("grid").grid_batch(
            np.ascontiguousarray(sub.xy), sub.counts.astype(np.int64), roll[start:stop], t[start:stop],
            profile.segment_table, profile.perimeter_mm, float(config.bin_mm), bins.first_bin, bins.n_bins_of_segment,
            bins.n_bins, float(config.glint_um), float(config.glint_reach_mm), int(config.glint_neighbours)))
    if outs:
        med, cnt, spread, glints = (np.concatenate(o) for o in zip(*outs))
    else:
        med, spread = np.zeros((0, bins.n_bins)), np.zeros((0, bins.n_bins))
        cnt, glints = np.zeros((0, bins.n_bins), np.int64), np.zeros(0, np.int64)
    fpos, b = np.nonzero(cnt >= config.min_points_per_bin)
    return _grid(fpos, b, med[fpos, b], cnt[fpos, b], spread[fpos, b], glints, bins, frames.n_frames, config)


def glint_mask(frame: np.ndarray, s_mm: np.ndarray, dev_um: np.ndarray, perimeter_mm: float,
               config: DeviationConfig) -> np.ndarray:
    """Glints (N,) among points in contour order within each frame (``frame`` grouped, ``s_mm`` and
    ``dev_um`` in that order): the NumPy form of the kernel's test (module docstring)."""
    n = frame.size
    _, start, count = np.unique(frame, return_index=True, return_counts=True)
    grp_start = np.repeat(start, count)
    grp_n = np.repeat(count, count)
    r = np.arange(n) - grp_start
    near = np.zeros(n, bool)
    agree = np.zeros(n, bool)
    for side in (-1, 1):
        reach = np.ones(n, bool)
        for j in range(1, config.glint_neighbours + 1):
            q = grp_start + np.mod(r + side * j, grp_n)
            d = np.abs(s_mm[q] - s_mm)
            d = np.minimum(d, perimeter_mm - d)
            reach &= (j < grp_n) & (d <= config.glint_reach_mm)
            near |= reach
            agree |= reach & (np.abs(dev_um[q] - dev_um) <= config.glint_um)
    return near & ~agree


def deviation_grid_reference(frames: PaddedFrames | RaggedFrames, registration: RegistrationResult, profile: BoreProfile,
                             config: DeviationConfig = DeviationConfig()) -> DeviationGrid:
    """NumPy reference of :func:`deviation_grid`: points of ``config.chunk_frames`` frames at a time,
    closest points by :meth:`BoreProfile.closest_reference`, contour order by a sort on (frame, bin,
    s), glints by :func:`glint_mask`, medians and spreads by :func:`group_median`."""
    bins = ContourBins.for_profile(profile, config.bin_mm)
    parts = []
    glints = np.zeros(frames.n_frames, np.int64)
    ok_rows = np.flatnonzero(registration.registered)
    for start in range(0, ok_rows.size, config.chunk_frames):
        rows = ok_rows[start:start + config.chunk_frames]
        sub = frames.subset(rows)
        cur = apply_pose(sub.xy, registration.roll_rad[rows], registration.t_mm[rows])
        c = profile.closest_reference(cur[sub.mask])
        dev_um, s = 1000.0 * c.distance_mm, c.s_mm
        fpos = np.broadcast_to(rows[:, None], sub.mask.shape)[sub.mask].astype(np.int64)
        b = bins.index(c.segment, s)
        order = np.lexsort((s, b, fpos))
        fpos, b, s, dev_um = fpos[order], b[order], s[order], dev_um[order]
        glint = glint_mask(fpos, s, dev_um, profile.perimeter_mm, config)
        np.add.at(glints, fpos[glint], 1)
        keep = ~glint
        key = fpos[keep] * bins.n_bins + b[keep]
        k, med, cnt = group_median(key, dev_um[keep])
        pos = np.searchsorted(k, key)
        _, mad, _ = group_median(key, np.abs(dev_um[keep] - med[pos]))
        parts.append((k, med, cnt, MAD_TO_SIGMA * mad))
    if parts:
        keys, med, cnt, spread = (np.concatenate([p[i] for p in parts]) for i in range(4))
    else:
        keys, med, cnt, spread = np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0)
    enough = cnt >= config.min_points_per_bin
    keys, med, cnt, spread = keys[enough], med[enough], cnt[enough], spread[enough]
    return _grid(keys // bins.n_bins, keys % bins.n_bins, med, cnt, spread, glints, bins, frames.n_frames, config)


@dataclass(frozen=True)
class RegionSummary:
    """Summary of the grid cells of each region over a run: arrays (R,) aligned with ``region``;
    ``mean_u95_um`` the 95 % uncertainty of ``mean_um`` and ``systematic_u95_um`` the part of it the
    split bound gives, which shifts every cell of the region together and so every figure of it;
    ``cell_u95_um`` the median 95 % uncertainty of its cells, that of a figure resting on one cell or a
    few (percentiles, extremes) (:mod:`analytics.uncertainty`; NaN when no pose uncertainty is stated)."""

    region: tuple[str, ...]
    mean_um: np.ndarray
    p01_um: np.ndarray
    p99_um: np.ndarray
    min_um: np.ndarray
    max_um: np.ndarray
    n_cells: np.ndarray
    mean_u95_um: np.ndarray = None
    systematic_u95_um: np.ndarray = None
    cell_u95_um: np.ndarray = None

    def __post_init__(self):
        for name in ("mean_u95_um", "systematic_u95_um", "cell_u95_um"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.full(len(self.region), np.nan))


def region_summary(grid: DeviationGrid) -> RegionSummary:
    """Mean, 1st and 99th percentile, minimum and maximum of the deviation cells per region, over
    the cells the wear statistics use (:attr:`DeviationGrid.usable`: trusted, not part of an event),
    so that a foreign body or a glint-made cell does not become the region's ``min_um``/``max_um``
    and drive its trend. Regions without any such cell are left out. ``mean_u95_um`` and
    ``systematic_u95_um`` come from the grid's ``uncertainty`` (NaN without one)."""
    from .uncertainty import region_mean_u95

    uncertainty = grid.uncertainty
    names, stats, unc = [], [], []
    use = grid.usable
    reg = grid.region[use]
    dev = grid.deviation_um[use]
    for i, name in enumerate(grid.bins.regions):
        v = dev[reg == i]
        if v.size == 0:
            continue
        p01, p99 = np.percentile(v, [1, 99])
        names.append(name)
        stats.append((v.mean(), p01, p99, v.min(), v.max(), v.size))
        if uncertainty is None:
            unc.append((np.nan, np.nan, np.nan))
        else:
            sel = use & (grid.region == i)
            unc.append((*region_mean_u95(uncertainty, sel), float(np.median(uncertainty.u95_um[sel]))))
    a = np.array(stats, dtype=float).reshape(-1, 6)
    u = np.array(unc, dtype=float).reshape(-1, 3)
    return RegionSummary(tuple(names), a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5].astype(np.int64),
                         u[:, 0], u[:, 1], u[:, 2])
