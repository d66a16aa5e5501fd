"""Where the bore wears: runs on a common axial grid, the wear-rate map, and change detection.

**Common z grid.** Every run of a launcher is resampled onto the nodes ``z_k = k * step_mm``
(``k`` integer; z from the breech-end datum, ``step_mm`` the trolley's step), so that cell (k, b) is
the same place of the bore in every inspection. Each contour bin's deviation is interpolated
linearly in z between the two frames bracketing the node (frames sorted by z; a node farther than
``step_mm`` from both, or outside the scan, is NaN; where one bracketing cell is empty the other
is used).

**Wear-rate map.** Per cell, the least-squares slope of the deviation against shot count over the
runs that have the cell (at least ``min_runs``): um/shot.

**Change detection.** Between two inspections A (earlier) and B, the change ``B - A`` per cell, less
the general change of its contour bin (the median change along the bore, see :class:`ChangeConfig`);
cells whose change exceeds ``threshold_um`` in magnitude are labelled into 8-connected areas
(``scipy.ndimage.label``), wear (positive) and deposit (negative) separately. Each area of at least
``min_cells`` cells is a :class:`Finding`: z and s range (cell edges), the region of its deepest
cell, area (cells x step x bin), depth (the signed extreme change, refined by a three-point Gaussian
interpolation of the peak in z and in s when its neighbours share its sign) and volume (sum of change
x cell area). The contour is not wrapped at s = 0 (an area across the start of the contour is reported
as two findings).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage  # ~35 ms once scipy.special (analytics.wear) is loaded, ~0.17 s alone

from .errors import ConfigError, DegenerateFitError

__all__ = ["ZGrid", "resample_z", "RateMap", "rate_map", "ChangeConfig", "Finding", "detect_changes"]


@dataclass(frozen=True)
class ZGrid:
    """A run on the common grid: ``deviation_um`` (K, B) at nodes ``z_mm`` (K,) = ``k0 + arange(K)``
    times ``step_mm`` and contour bin centres ``s_mm`` (B,) of width ``bin_mm``."""

    k0: int
    step_mm: float
    bin_mm: float
    s_mm: np.ndarray
    deviation_um: np.ndarray

    @property
    def z_mm(self) -> np.ndarray:
        return (self.k0 + np.arange(self.deviation_um.shape[0])) * self.step_mm

    def window(self, k0: int, k1: int) -> np.ndarray:
        """Rows for nodes k0..k1-1 (NaN where this run has none): (k1 - k0, B)."""
        out = np.full((k1 - k0, self.deviation_um.shape[1]), np.nan)
        a, b = max(k0, self.k0), min(k1, self.k0 + self.deviation_um.shape[0])
        if b > a:
            out[a - k0:b - k0] = self.deviation_um[a - self.k0:b - self.k0]
        return out


def resample_z(z_mm, dense_um, step_mm: float, bin_mm: float, s_mm) -> ZGrid:
    """Resample a run's dense grid ``dense_um`` (F, B) at frame positions ``z_mm`` (F,) onto the
    common nodes ``k * step_mm``."""
    z = np.asarray(z_mm, float)
    d = np.asarray(dense_um, float)
    if d.ndim != 2 or z.shape != (d.shape[0],):
        raise ValueError(f"expected z_mm (F,) and dense_um (F, B), got {z.shape} and {d.shape}")
    if not step_mm > 0:
        raise ConfigError(f"expected a positive step in mm, got {step_mm}", field="step_mm")
    ok = np.isfinite(z)
    z, d = z[ok], d[ok]
    if z.size < 2:
        raise DegenerateFitError(f"resampling needs at least 2 frames with a position, got {z.size}")
    order = np.argsort(z, kind="stable")
    z, d = z[order], d[order]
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
    return ZGrid(k0, float(step_mm), float(bin_mm), np.asarray(s_mm, float), out)


@dataclass(frozen=True)
class RateMap:
    """Wear rate per cell: ``rate_um_per_shot`` (K, B), ``n_runs`` (K, B) at ``z_mm`` (K,), ``s_mm`` (B,)."""

    z_mm: np.ndarray
    s_mm: np.ndarray
    rate_um_per_shot: np.ndarray
    n_runs: np.ndarray


def rate_map(grids: list[ZGrid], shots, min_runs: int = 3) -> RateMap:
    """Least-squares slope of deviation against shot count per cell over ``grids`` (R runs, all on the
    same step and bins) with shot counts ``shots`` (R,). Cells seen by fewer than ``min_runs`` runs
    (or at a single shot count) are NaN."""
    x = np.asarray(shots, float)
    if len(grids) != x.size or not grids:
        raise ValueError(f"expected one shot count per grid, got {len(grids)} grids and {x.size} shot counts")
    k0 = min(g.k0 for g in grids)
    k1 = max(g.k0 + g.deviation_um.shape[0] for g in grids)
    y = np.stack([g.window(k0, k1) for g in grids])  # (R, K, B)
    m = np.isfinite(y)
    n = m.sum(0)
    xx = np.where(m, x[:, None, None], 0.0)
    yy = np.where(m, y, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        xm = xx.sum(0) / n
        ym = yy.sum(0) / n
        dx = np.where(m, x[:, None, None] - xm, 0.0)
        sxx = (dx * dx).sum(0)
        rate = (dx * (yy - np.where(m, ym, 0.0))).sum(0) / sxx
    rate = np.where((n >= min_runs) & (sxx > 0), rate, np.nan)
    return RateMap((k0 + np.arange(k1 - k0)) * grids[0].step_mm, grids[0].s_mm, rate, n)


@dataclass(frozen=True)
class ChangeConfig:
    """Change detection: a cell changed when ``|B - A| > threshold_um``; an area needs ``min_cells``.
    With ``remove_general`` the general wear of each contour bin between the two inspections (the
    median change along the bore at that s) is subtracted first, so the findings are the local
    changes (pits, foreign bodies, local erosion), not the whole rail wearing evenly."""

    threshold_um: float = 50.0
    min_cells: int = 2
    remove_general: bool = True

    def __post_init__(self):
        if not self.threshold_um > 0:
            raise ConfigError(f"expected a positive threshold, got {self.threshold_um}", field="change.threshold_um")
        if self.min_cells < 1:
            raise ConfigError(f"expected at least 1, got {self.min_cells}", field="change.min_cells")


@dataclass(frozen=True)
class Finding:
    """A connected area whose deviation changed by more than the threshold between two inspections.

    ``kind`` 'wear' (deviation grew, material lost) or 'deposit' (deviation fell: deposit, foreign
    body); ``depth_um`` signed peak change at (``z_peak_mm``, ``s_peak_mm``); ranges are cell edges."""

    kind: str
    z_min_mm: float
    z_max_mm: float
    s_min_mm: float
    s_max_mm: float
    z_peak_mm: float
    s_peak_mm: float
    region_index: int
    n_cells: int
    area_mm2: float
    depth_um: float
    volume_mm3: float


def _gauss_peak(vm: float, v0: float, vp: float) -> tuple[float, float]:
    """Sub-cell offset (cells) and peak of a Gaussian through three samples of one sign, else (0, v0)."""
    a = np.array([vm, v0, vp]) * np.sign(v0)
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        return 0.0, v0
    lm, l0, lp = np.log(a)
    den = lm - 2 * l0 + lp
    if den >= 0:
        return 0.0, v0
    off = 0.5 * (lm - lp) / den
    if abs(off) > 0.5:
        return 0.0, v0
    peak = np.exp(l0 - 0.25 * (lm - lp) * off)
    return float(off), float(np.sign(v0) * peak)


def detect_changes(a: ZGrid, b: ZGrid, bin_region: np.ndarray, config: ChangeConfig = ChangeConfig()) -> list[Finding]:
    """Findings between inspection ``a`` (earlier) and ``b`` (later) on the same grid.
    ``bin_region`` (B,) region index of each contour bin."""
    if a.step_mm != b.step_mm or a.deviation_um.shape[1] != b.deviation_um.shape[1]:
        raise ValueError("the two grids must share the z step and the contour bins")
    k0, k1 = max(a.k0, b.k0), min(a.k0 + a.deviation_um.shape[0], b.k0 + b.deviation_um.shape[0])
    if k1 <= k0:
        return []
    diff = b.window(k0, k1) - a.window(k0, k1)
    if config.remove_general:
        with np.errstate(all="ignore"):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                general = np.nanmedian(diff, axis=0)
        diff = diff - np.nan_to_num(general)[None, :]
    step, bw = a.step_mm, a.bin_mm
    cell = step * bw
    s = a.s_mm
    z = (k0 + np.arange(k1 - k0)) * step
    out = []
    structure = np.ones((3, 3), bool)
    for kind, sign in (("wear", 1.0), ("deposit", -1.0)):
        mask = np.nan_to_num(sign * diff, nan=0.0) > config.threshold_um
        labels, n = ndimage.label(mask, structure=structure)
        if n == 0:
            continue
        for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
            sub = labels[sl] == lab
            cnt = int(sub.sum())
            if cnt < config.min_cells:
                continue
            vals = np.where(sub, diff[sl], np.nan)
            i, j = np.unravel_index(np.nanargmax(sign * vals), vals.shape)
            gi, gj = i + sl[0].start, j + sl[1].start

            def at(r, c):
                if 0 <= r < diff.shape[0] and 0 <= c < diff.shape[1]:
                    return diff[r, c]
                return np.nan
            v0 = diff[gi, gj]
            oz, pz = _gauss_peak(at(gi - 1, gj), v0, at(gi + 1, gj))
            os_, ps = _gauss_peak(at(gi, gj - 1), v0, at(gi, gj + 1))
            # separable Gaussian: peak = v0 * (pz / v0) * (ps / v0)
            depth = float(v0 * (pz / v0) * (ps / v0))
            rows, cols = np.nonzero(sub)
            rows, cols = rows + sl[0].start, cols + sl[1].start
            out.append(Finding(kind, float(z[rows.min()] - 0.5 * step), float(z[rows.max()] + 0.5 * step),
                               float(s[cols.min()] - 0.5 * bw), float(s[cols.max()] + 0.5 * bw),
                               float(z[gi] + oz * step), float(s[gj] + os_ * bw), int(bin_region[gj]), cnt,
                               cnt * cell, depth, float(np.nansum(vals) * 1e-3 * cell)))
    out.sort(key=lambda f: -abs(f.depth_um))
    return out
