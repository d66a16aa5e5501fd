"""Change findings between two inspections that rest on measured evidence.

Between inspection A (earlier) and B, on the common z grid (:mod:`analytics.zgrid`), the change
``B - A`` per node cell less the **general change** of its contour bin (the median change along the
bore: the whole rail wearing evenly is not a finding). A node cell is a candidate when its change
exceeds ``max(threshold_um, k_sigma x sqrt(sigma_A^2 + sigma_B^2))``: the threshold and what the two
cells' noise explains (``sigma`` = the standard error of a cell's median, ``1.2533 x spread /
sqrt(n_points)``). Candidates form 8-connected areas, wear (+) and deposit (-) apart.

A node value is an interpolation between two frames, so one frame's cell is copied onto two nodes;
an area of node cells is therefore only a hypothesis. It becomes a :class:`Finding` when B's
**measured cells** (B's frames within a step of the area, in its bins, each compared with A at the
frame's own z) confirm it: at least ``min_cells`` measured cells over at least ``min_frames``
frames whose own change passes the same test, not all of them in bins next to a junction. The
finding's depth and peak come from the measured cells only: the largest confirmed change, refined
to the top of a Gaussian through its measured 3 x 3 neighbourhood when that is a smooth peak, never
beyond 1.3 x the measured value (the old three-point refinement on node values read -13,532 um for
a 5 mm foreign body whose cells read -5,011 um, and -1,002 um from a -815 um glint cell); it carries its support (``n_frames``, ``n_measured``) and ``snr``, the
depth over the median noise of its confirming cells. Cells that are not usable (untrusted, events)
are NaN in both grids and never take part. The contour is not wrapped at s = 0.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from .errors import ConfigError
from .zgrid import ZGrid

__all__ = ["ChangeConfig", "FrameCells", "Finding", "cell_sigma_um", "detect_changes"]

MEDIAN_SE = 1.2533  # standard error of a normal sample's median, in units of sigma / sqrt(n)


@dataclass(frozen=True)
class ChangeConfig:
    """Change detection settings (module docstring). ``min_sigma_um`` floors a cell's standard
    error (a spread from three points can be near zero)."""

    threshold_um: float = 50.0
    k_sigma: float = 5.0
    min_cells: int = 2
    min_frames: int = 2
    min_sigma_um: float = 2.0
    remove_general: bool = True

    def __post_init__(self):
        if not self.threshold_um > 0:
            raise ConfigError(f"expected a positive threshold, got {self.threshold_um}", field="change.threshold_um")
        if self.min_cells < 1 or self.min_frames < 1:
            raise ConfigError("expected min_cells >= 1 and min_frames >= 1", field="change")


def cell_sigma_um(spread_um: np.ndarray, n_points: np.ndarray, min_sigma_um: float = 2.0) -> np.ndarray:
    """Standard error (um) of cells' medians from their spread and point count."""
    n = np.maximum(np.asarray(n_points, float), 1.0)
    return np.maximum(MEDIAN_SE * np.asarray(spread_um, float) / np.sqrt(n), min_sigma_um)


@dataclass(frozen=True)
class FrameCells:
    """A run's measured cells in bore order: ``z_mm`` (F,), ``deviation_um`` and ``sigma_um`` (F, B),
    NaN where a cell is empty or not usable."""

    z_mm: np.ndarray
    deviation_um: np.ndarray
    sigma_um: np.ndarray


@dataclass(frozen=True)
class Finding:
    """A connected area whose deviation changed between two inspections, confirmed by measured cells.

    ``kind`` 'wear' (deviation grew) or 'deposit' (fell); ``depth_um`` the largest confirmed measured
    change, at (``z_peak_mm``, ``s_peak_mm``); ranges are node-cell edges; ``n_cells`` node cells,
    ``area_mm2``, ``volume_mm3`` over them; support: ``n_frames`` frames and ``n_measured`` measured
    cells of the later run confirm it; ``noise_um`` their median noise, ``snr`` = |depth| / noise."""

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
    n_frames: int
    n_measured: int
    noise_um: float
    snr: float


def _sig(g: ZGrid, k0: int, k1: int) -> np.ndarray:
    return np.zeros((k1 - k0, g.deviation_um.shape[1])) if g.sigma_um is None else g.window(k0, k1, g.sigma_um)


def detect_changes(a: ZGrid, b: ZGrid, b_cells: FrameCells, bins,
                   config: ChangeConfig = ChangeConfig()) -> list[Finding]:
    """Findings between inspection ``a`` (earlier) and ``b`` (later) on the same grid; ``b_cells``
    the later run's measured cells (what ``b`` was resampled from); ``bins`` their
    :class:`~analytics.bins.ContourBins`."""
    if a.step_mm != b.step_mm or a.deviation_um.shape[1] != b.deviation_um.shape[1]:
        raise ValueError("the two grids must share the z step and the contour bins")
    k0, k1 = max(a.k0, b.k0), min(a.k0 + a.deviation_um.shape[0], b.k0 + b.deviation_um.shape[0])
    if k1 <= k0:
        return []
    diff = b.window(k0, k1) - a.window(k0, k1)
    general = np.zeros(diff.shape[1])
    if config.remove_general:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            general = np.nan_to_num(np.nanmedian(diff, axis=0))
        diff = diff - general[None, :]
    noise = np.sqrt(_sig(a, k0, k1) ** 2 + _sig(b, k0, k1) ** 2)
    limit = np.maximum(config.threshold_um, config.k_sigma * np.nan_to_num(noise))
    step, bw = a.step_mm, a.bin_mm
    z = (k0 + np.arange(k1 - k0)) * step
    out = []
    for kind, sign in (("wear", 1.0), ("deposit", -1.0)):
        mask = np.nan_to_num(sign * diff, nan=0.0) > limit
        if not mask.any():  # nothing changed beyond the limit: scipy.ndimage (~0.2 s to load) is not needed
            continue
        from scipy import ndimage

        labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
        for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
            sub = labels[sl] == lab
            rows, cols = np.nonzero(sub)
            rows, cols = rows + sl[0].start, cols + sl[1].start
            ev = _evidence(a, b_cells, bins, z[rows.min()] - step, z[rows.max()] + step, np.unique(cols),
                           general, sign, config)
            if ev is None:
                continue
            zp, col, depth, n_frames, n_meas, nz, sp = ev
            vals = np.where(sub, diff[sl], np.nan)
            cnt = int(sub.sum())
            out.append(Finding(kind, float(z[rows.min()] - 0.5 * step), float(z[rows.max()] + 0.5 * step),
                               float(bins.lo_mm[cols.min()]), float(bins.hi_mm[cols.max()]), float(zp),
                               float(bins.centres_mm[col] + sp), int(bins.region[col]), cnt, cnt * step * bw,
                               float(depth), float(np.nansum(vals) * 1e-3 * step * bw), n_frames, n_meas,
                               float(nz), float(abs(depth) / max(nz, config.min_sigma_um))))
    out.sort(key=lambda f: -abs(f.depth_um))
    return out


def _evidence(a: ZGrid, cells: FrameCells, bins, z_lo: float, z_hi: float, cols: np.ndarray, general: np.ndarray,
              sign: float, config: ChangeConfig):
    """(z_peak, bin, depth, n_frames, n_measured, noise, s offset of the peak) of an area's
    confirmation by the later run's measured cells in its bins ``cols`` and z range, or None when
    they do not confirm it. The depth is the largest confirmed measured change, or, when its 3 x 3
    measured neighbourhood is a smooth peak, the top of the Gaussian through it (:func:`_gauss_peak`,
    at most 1.3 x the measured value: the cells sample a pit up to half a step and half a bin off
    its centre, 270 um for a 300 um pit)."""
    rows = np.flatnonzero((cells.z_mm >= z_lo) & (cells.z_mm <= z_hi))
    if rows.size == 0:
        return None
    zf = cells.z_mm[rows]
    ref = a.at_z(zf)[:, cols]
    asig = (np.zeros_like(ref) if a.sigma_um is None
            else ZGrid(a.k0, a.step_mm, a.bin_mm, a.s_mm, a.sigma_um).at_z(zf)[:, cols])
    d = cells.deviation_um[rows][:, cols] - ref - general[cols][None, :]
    s = np.sqrt(np.nan_to_num(cells.sigma_um[rows][:, cols]) ** 2 + np.nan_to_num(asig) ** 2)
    ok = np.nan_to_num(sign * d, nan=0.0) > np.maximum(config.threshold_um, config.k_sigma * s)
    n_frames = int(ok.any(axis=1).sum())
    if n_frames < config.min_frames or ok.sum() < config.min_cells:
        return None
    if bins.at_junction[cols[ok.any(axis=0)]].all():
        return None  # bins next to a junction never make a finding alone
    i, j = np.unravel_index(np.argmax(np.where(ok, sign * d, -np.inf)), d.shape)
    zp, col, depth = float(zf[i]), int(cols[j]), float(d[i, j])
    # the peak between the measured samples: a Gaussian through the measured 3 x 3 neighbourhood
    r0 = rows[i]
    nb_rows = np.arange(r0 - 1, r0 + 2)
    nb_cols = np.arange(col - 1, col + 2)
    if nb_rows.min() >= 0 and nb_rows.max() < cells.z_mm.size and nb_cols.min() >= 0 and nb_cols.max() < bins.n_bins:
        zn = cells.z_mm[nb_rows]
        dn = cells.deviation_um[nb_rows][:, nb_cols] - a.at_z(zn)[:, nb_cols] - general[nb_cols][None, :]
        zp, sp, depth = _gauss_peak(zn - zf[i], bins.centres_mm[nb_cols] - bins.centres_mm[col], sign * dn,
                                    sign * depth, a.step_mm, float(bins.width_mm[col]))
        return zf[i] + zp, col, sign * depth, n_frames, int(ok.sum()), float(np.median(s[ok])), sp
    return zp, col, depth, n_frames, int(ok.sum()), float(np.median(s[ok])), 0.0


def _gauss_peak(dz, ds, v, measured, step_mm, width_mm, most=1.3):
    """(z offset, s offset, peak) of a separable Gaussian fitted (least squares on the logarithm) to a
    3 x 3 neighbourhood ``v`` of measured positive changes at offsets ``dz`` (3,) and ``ds`` (3,)
    from the largest, ``measured``. The measured value is kept when the neighbourhood is not all
    positive, the fit is not a peak, its vertex lies beyond a step / a bin, or it would exceed
    ``most`` x the measured value (a flat top or a spike is not a Gaussian)."""
    if not np.all(np.isfinite(v)) or np.any(v <= 0):
        return 0.0, 0.0, measured
    zz, ss = np.meshgrid(dz, ds, indexing="ij")
    m = np.stack([np.ones(9), zz.ravel(), zz.ravel() ** 2, ss.ravel(), ss.ravel() ** 2], axis=1)
    c = np.linalg.lstsq(m, np.log(v.ravel()), rcond=None)[0]
    if c[2] >= 0 or c[4] >= 0:
        return 0.0, 0.0, measured
    oz, os_ = -c[1] / (2 * c[2]), -c[3] / (2 * c[4])
    if abs(oz) > step_mm or abs(os_) > width_mm:
        return 0.0, 0.0, measured
    peak = float(np.exp(c[0] - c[1] ** 2 / (4 * c[2]) - c[3] ** 2 / (4 * c[4])))
    if not measured <= peak <= most * measured:
        return 0.0, 0.0, measured
    return float(oz), float(os_), peak
