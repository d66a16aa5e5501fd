"""Where the bore wears: runs on a common axial grid, the wear-rate map, and change detection.

**Common z grid.** Every run of a launcher is resampled onto the nodes ``z_k = k * step_mm``
(``k`` integer; z from the breech-end datum, ``step_mm`` the trolley's step), so that cell (k, b) is
the same place of the bore in every inspection. Each contour bin's deviation is interpolated
linearly in z between the two frames bracketing the node (frames sorted by z; a node farther than
``step_mm`` from both, or outside the scan, is NaN; where one bracketing cell is empty the other
is used).

**Wear-rate map.** Per cell, the least-squares slope of the deviation against shot count over the
runs that have the cell (at least ``min_runs``): um/shot, from running sums (:class:`RateSums`).

Change detection between two inspections on this grid is :mod:`analytics.findings`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError, DegenerateFitError

__all__ = ["ZGrid", "resample_z", "RateMap", "RateSums", "rate_map"]


@dataclass(frozen=True)
class ZGrid:
    """A run on the common grid: ``deviation_um`` (K, B) at nodes ``z_mm`` (K,) = ``k0 + arange(K)``
    times ``step_mm`` and contour bin centres ``s_mm`` (B,) of width ``bin_mm``."""

    k0: int
    step_mm: float
    bin_mm: float
    s_mm: np.ndarray
    deviation_um: np.ndarray
    #: standard error of each node's value (K, B), um, when the run's cells carried one (else None)
    sigma_um: np.ndarray | None = None

    @property
    def z_mm(self) -> np.ndarray:
        return (self.k0 + np.arange(self.deviation_um.shape[0])) * self.step_mm

    def window(self, k0: int, k1: int, values: np.ndarray | None = None) -> np.ndarray:
        """Rows for nodes k0..k1-1 (NaN where this run has none): (k1 - k0, B), of ``deviation_um``
        or of ``values`` (K, B) (e.g. ``sigma_um``)."""
        v = self.deviation_um if values is None else values
        out = np.full((k1 - k0, v.shape[1]), np.nan)
        a, b = max(k0, self.k0), min(k1, self.k0 + v.shape[0])
        if b > a:
            out[a - k0:b - k0] = v[a - self.k0:b - self.k0]
        return out

    def at_z(self, z_mm: np.ndarray) -> np.ndarray:
        """Values (N, B) at axial positions ``z_mm`` (N,), linear between nodes (NaN outside)."""
        p = np.asarray(z_mm, float) / self.step_mm - self.k0
        k = self.deviation_um.shape[0]
        lo = np.clip(np.floor(p).astype(np.int64), 0, max(k - 2, 0))
        hi = np.minimum(lo + 1, k - 1)
        w = np.clip(p - lo, 0.0, 1.0)[:, None]
        a, b = self.deviation_um[lo], self.deviation_um[hi]
        out = np.where(np.isnan(a), b, np.where(np.isnan(b), a, (1 - w) * a + w * b))
        out[(p < -0.5) | (p > k - 0.5)] = np.nan
        return out


def resample_z(z_mm, dense_um, step_mm: float, bin_mm: float, s_mm, sigma_um=None) -> ZGrid:
    """Resample a run's dense grid ``dense_um`` (F, B) at frame positions ``z_mm`` (F,) onto the
    common nodes ``k * step_mm`` (and the cells' standard errors ``sigma_um`` (F, B), if given, the
    same way)."""
    z = np.asarray(z_mm, float)
    d = np.asarray(dense_um, float)
    if d.ndim != 2 or z.shape != (d.shape[0],):
        raise ValueError(f"expected z_mm (F,) and dense_um (F, B), got {z.shape} and {d.shape}")
    if not step_mm > 0:
        raise ConfigError(f"expected a positive step in mm, got {step_mm}", field="step_mm")
    ok = np.isfinite(z)
    z, d = z[ok], d[ok]
    sg = None if sigma_um is None else np.asarray(sigma_um, float)[ok]
    if z.size < 2:
        raise DegenerateFitError(f"resampling needs at least 2 frames with a position, got {z.size}")
    order = np.argsort(z, kind="stable")
    z, d = z[order], d[order]
    sg = None if sg is None else sg[order]
    k0 = int(np.ceil(z[0] / step_mm))
    k1 = int(np.floor(z[-1] / step_mm)) + 1
    nodes = np.arange(k0, k1) * step_mm
    hi = np.clip(np.searchsorted(z, nodes, side="left"), 1, z.size - 1)
    lo = hi - 1
    gap = z[hi] - z[lo]
    w = np.where(gap > 0, (nodes - z[lo]) / np.where(gap > 0, gap, 1.0), 0.0)[:, None]
    a, b = d[lo], d[hi]
    out = (1 - w) * a + w * b
    out = np.where(np.isnan(a), b, np.where(np.isnan(b), a, out))
    far = (np.minimum(np.abs(nodes - z[lo]), np.abs(z[hi] - nodes)) > step_mm)
    out[far] = np.nan
    sig = None
    if sg is not None:
        sa, sb = sg[lo], sg[hi]
        sig = np.where(np.isnan(sa), sb, np.where(np.isnan(sb), sa, (1 - w) * sa + w * sb))
        sig[far] = np.nan
    return ZGrid(k0, float(step_mm), float(bin_mm), np.asarray(s_mm, float), out, sig)


@dataclass(frozen=True)
class RateMap:
    """Wear rate per cell: ``rate_um_per_shot`` (K, B), ``n_runs`` (K, B) at ``z_mm`` (K,), ``s_mm`` (B,)."""

    z_mm: np.ndarray
    s_mm: np.ndarray
    rate_um_per_shot: np.ndarray
    n_runs: np.ndarray


@dataclass
class RateSums:
    """The wear-rate map's least-squares fit as running sums, one run at a time (``add``), so that a
    launcher's map after one more inspection costs one grid, not all of them.

    Per cell (k, b) of nodes ``k0 + arange(K)``: ``n`` runs with a value, and over them the sums of
    ``x = shots - x0`` (``sx``, ``sxx``: integers, exact) and of the deviation ``y`` (``sy``, ``sxy``).
    The slope is ``(n sxy - sx sy) / (n sxx - sx^2)``, the denominator exact in integers (zero exactly
    when every run of the cell has the same shot count). ``x0`` (the first run's shot count) keeps
    the sums small. Adding the same grids in the same order gives the same bits, whichever process
    adds them: the incremental fleet refresh relies on it (pipelines/fleet_fold.py)."""

    step_mm: float
    s_mm: np.ndarray
    x0: int
    k0: int = 0
    n: np.ndarray | None = None
    sx: np.ndarray | None = None
    sxx: np.ndarray | None = None
    sy: np.ndarray | None = None
    sxy: np.ndarray | None = None

    ARRAYS = ("n", "sx", "sxx", "sy", "sxy")

    def add(self, grid: ZGrid, shots: int) -> None:
        """Add one run's grid (same step and bins) at shot count ``shots`` (an integer)."""
        if int(shots) != shots:
            raise ValueError(f"expected an integer shot count, got {shots}")
        if grid.step_mm != self.step_mm or (self.n is not None and grid.deviation_um.shape[1] != self.n.shape[1]):
            raise ValueError("the grid must share the sums' z step and contour bins")
        g0, g1 = grid.k0, grid.k0 + grid.deviation_um.shape[0]
        if self.n is None:
            self.k0, self.s_mm = g0, np.asarray(grid.s_mm, float)
            shape = (g1 - g0, grid.deviation_um.shape[1])
            self.n, self.sx, self.sxx = (np.zeros(shape, np.int64) for _ in range(3))
            self.sy, self.sxy = np.zeros(shape), np.zeros(shape)
        k0, k1 = min(self.k0, g0), max(self.k0 + self.n.shape[0], g1)
        if (k0, k1) != (self.k0, self.k0 + self.n.shape[0]):  # the new run reaches further: widen
            for name in self.ARRAYS:
                old = getattr(self, name)
                new = np.zeros((k1 - k0, old.shape[1]), old.dtype)
                new[self.k0 - k0:self.k0 - k0 + old.shape[0]] = old
                setattr(self, name, new)
            self.k0 = k0
        y = grid.window(self.k0, self.k0 + self.n.shape[0])
        m = np.isfinite(y)
        x = int(shots) - int(self.x0)
        self.n += m
        self.sx += np.where(m, x, 0)
        self.sxx += np.where(m, x * x, 0)
        self.sy += np.where(m, y, 0.0)
        self.sxy += np.where(m, x * y, 0.0)

    def rate_map(self, min_runs: int = 3) -> RateMap:
        """The map: slope per cell, NaN for cells of fewer than ``min_runs`` runs or one shot count."""
        den = self.n * self.sxx - self.sx * self.sx
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = (self.n * self.sxy - self.sx * self.sy) / den
        rate = np.where((self.n >= min_runs) & (den > 0), rate, np.nan)
        return RateMap((self.k0 + np.arange(self.n.shape[0])) * self.step_mm, np.asarray(self.s_mm, float),
                       rate, self.n.copy())


def rate_map(grids: list[ZGrid], shots, min_runs: int = 3) -> RateMap:
    """Least-squares slope of deviation against shot count per cell over ``grids`` (R runs, all on the
    same step and bins) with integer shot counts ``shots`` (R,) (:class:`RateSums`). Cells seen by
    fewer than ``min_runs`` runs (or at a single shot count) are NaN."""
    x = np.asarray(shots)
    if len(grids) != x.size or not grids:
        raise ValueError(f"expected one shot count per grid, got {len(grids)} grids and {x.size} shot counts")
    sums = RateSums(grids[0].step_mm, grids[0].s_mm, int(x[0]))
    for g, sh in zip(grids, x):
        sums.add(g, int(sh))
    return sums.rate_map(min_runs)
