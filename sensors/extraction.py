"""Ring-stripe and dot-laser spot extraction: pixels -> laser-plane millimetres.

**Stripe** (grey-gravity across the stripe, vectorised over the whole image):

1. smooth the image with an anisotropic Gaussian, ``smooth_px`` across the runs of step 3 and
   ``smooth_along_px`` along them' normal (for row runs: 1 px along the row, 3 px along the column),
   which for the parts of the ring that row runs measure is *along* the stripe: the stripe centre
   stays put while speckle and noise are averaged (and likewise for column runs);
2. threshold at ``T = max(min_level, threshold_frac * peak)`` (``peak`` = a high percentile of the
   smoothed image, robust to a few saturated or glinting pixels);
3. every run of above-threshold pixels along a **row** and along a **column** is one crossing of the
   stripe; its sub-pixel centre is the grey-gravity centroid ``sum((g - T) * x) / sum(g - T)`` along
   the run. A straight stripe crossed at any angle has a symmetric cross-section along the run, so
   rows give the steep parts of the ring and columns the flat parts; runs longer than
   ``max_run_px`` (a stripe crossed nearly along its length, or a blob) or shorter than
   ``min_run_px`` (noise) are dropped, as are runs whose summed weight is below ``min_weight_frac``
   of the median run (weak stray reflections);
4. the centres (distorted pixels) are undistorted and mapped to the laser plane by eq. 2 inverted
   (``CameraModel.pixel_to_plane``). Undistorting the sub-pixel points rather than the image gives
   the same geometry without resampling the image (no interpolation bias, and much faster);
5. the points are thinned to an even density along the stripe (``max_points_per_mm``,
   :func:`uniform_density`), so that registration is not biased towards the parts of the ring the
   camera happens to see with more pixels.

Saturation clips the top of the cross-section symmetrically, so the centroid is unbiased; a missing
sector simply yields no points; remaining stray points are outliers for TrICP's trimming.

**Spot**: the brightest blob within ``spot_search_mm`` of the laser-plane origin; its centroid over
the pixels above ``spot_threshold_frac`` of its peak (above the local background), mapped to mm.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .camera import CameraModel


@dataclass(frozen=True)
class ExtractionConfig:
    smooth_px: float = 1.0
    smooth_along_px: float = 3.0
    threshold_frac: float = 0.3
    min_level: float = 25.0
    peak_percentile: float = 99.95
    min_run_px: int = 2
    max_run_px: int = 16
    min_weight_frac: float = 0.5
    max_cross_angle_deg: float = 55.0
    max_points_per_mm: float = 8.0
    density_radius_mm: float = 0.5
    spot_search_mm: float = 12.0
    spot_threshold_frac: float = 0.2
    spot_window_px: int = 10

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class FrameExtraction:
    """One frame's extraction: stripe points ``xy_mm`` (N, 2) and pixels ``uv_px`` (N, 2), the spot
    ``spot_mm`` (2,) (NaN if not found) and ``spot_px`` (2,)."""

    xy_mm: np.ndarray
    uv_px: np.ndarray
    spot_mm: np.ndarray
    spot_px: np.ndarray


def _runs(lin: np.ndarray, along: np.ndarray, weight: np.ndarray, cfg: ExtractionConfig):
    """Runs of consecutive linear indices ``lin`` (sorted) -> (centroid along the run, first linear index
    of the run, weight sum) for accepted runs."""
    if lin.size == 0:
        return np.zeros(0), np.zeros(0, np.int64), np.zeros(0)
    brk = np.flatnonzero(np.diff(lin) != 1) + 1
    starts = np.concatenate([[0], brk])
    lengths = np.diff(np.concatenate([starts, [lin.size]]))
    wsum = np.add.reduceat(weight, starts)
    xsum = np.add.reduceat(weight * along, starts)
    ok = (lengths >= cfg.min_run_px) & (lengths <= cfg.max_run_px) & (wsum > 0)
    if ok.any():
        ok &= wsum >= cfg.min_weight_frac * np.median(wsum[ok])
    return xsum[ok] / wsum[ok], lin[starts[ok]], wsum[ok]


def _blur(img: np.ndarray, sx: float, sy: float) -> np.ndarray:
    import cv2

    if sx <= 0 and sy <= 0:
        return img
    return cv2.GaussianBlur(img, (0, 0), sigmaX=max(sx, 1e-3), sigmaY=max(sy, 1e-3))


def _crossings(g: np.ndarray, along_rows: bool, cfg: ExtractionConfig) -> np.ndarray:
    """Grey-gravity centres (N, 2) (u, v) of the above-threshold runs of ``g`` along its rows
    (``along_rows``) or its columns, kept where the run crosses the stripe at a steep angle."""
    h, w = g.shape
    peak = float(np.percentile(g[::4, ::4], cfg.peak_percentile))
    thr = max(cfg.min_level, cfg.threshold_frac * peak)
    mask = g > thr
    mask[:, -1] = False  # runs never wrap from one row (column) to the next
    mask[-1, :] = False
    if along_rows:
        ys, xs = np.nonzero(mask)
        lin = ys.astype(np.int64) * w + xs
        pos = xs
    else:
        xs, ys = np.nonzero(mask.T)  # column-major order
        lin = xs.astype(np.int64) * h + ys
        pos = ys
    wt = (g[ys, xs] - thr).astype(np.float64)
    c, first, _ = _runs(lin, pos.astype(np.float64), wt, cfg)
    if along_rows:
        uv = np.column_stack([c, (first // w).astype(np.float64)])
    else:
        uv = np.column_stack([(first // h).astype(np.float64), c])
    # keep a crossing only where the run really crosses the stripe: the ridge normal (eigenvector of
    # the Hessian's most negative eigenvalue, as in Steger's method) must be within
    # ``max_cross_angle_deg`` of the run direction. Otherwise speckle breaks a run *along* the stripe
    # into short fragments whose across-stripe coordinate is an integer row/column (a bias of up to
    # half a pixel).
    keep = _normal_component(g, uv, axis=0 if along_rows else 1) >= np.cos(np.deg2rad(cfg.max_cross_angle_deg))
    return uv[keep]


def stripe_pixels(image: np.ndarray, cfg: ExtractionConfig = ExtractionConfig()) -> np.ndarray:
    """Sub-pixel stripe centres (N, 2) in distorted pixel coordinates (u = column, v = row) of a grey
    image (H, W): crossings along rows (the steep parts of the ring), then along columns (the flat
    parts). For each direction the image is smoothed anisotropically, ``smooth_px`` across the runs
    and ``smooth_along_px`` along the stripe (i.e. across the runs' direction): a blur along a straight
    stripe leaves its centre line in place and averages the speckle."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image must be grey with shape (H, W), got {img.shape}")
    x0, y0, x1, y1 = _roi(img, cfg)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return np.zeros((0, 2))
    f = img[y0:y1, x0:x1].astype(np.float32)
    rows_uv = _crossings(_blur(f, cfg.smooth_px, cfg.smooth_along_px), True, cfg)
    cols_uv = _crossings(_blur(f, cfg.smooth_along_px, cfg.smooth_px), False, cfg)
    return np.vstack([rows_uv, cols_uv]) + [x0, y0]


def _roi(img: np.ndarray, cfg: ExtractionConfig, cell: int = 8, margin_cells: int = 2):
    """Bounding box (x0, y0, x1, y1) px of the bright part of the image (the ring), from an
    8x-downsampled copy; the rest of the image is not processed."""
    import cv2

    h, w = img.shape
    small = cv2.resize(img, (w // cell, h // cell), interpolation=cv2.INTER_AREA)
    if small.size == 0:
        return 0, 0, w, h
    level = max(0.5 * cfg.min_level, 0.1 * float(small.max()))
    ys, xs = np.nonzero(small > level)
    if ys.size == 0:
        return 0, 0, 0, 0
    x0 = max(0, (xs.min() - margin_cells) * cell)
    y0 = max(0, (ys.min() - margin_cells) * cell)
    x1 = min(w, (xs.max() + 1 + margin_cells) * cell)
    y1 = min(h, (ys.max() + 1 + margin_cells) * cell)
    return int(x0), int(y0), int(x1), int(y1)


def _normal_component(g: np.ndarray, uv: np.ndarray, axis: int) -> np.ndarray:
    """|component| along x (axis 0) or y (axis 1) of the unit ridge normal at the pixels nearest ``uv``."""
    if len(uv) == 0:
        return np.zeros(0)
    h, w = g.shape
    i = np.clip(np.rint(uv[:, 0]).astype(np.int64), 1, w - 2)
    j = np.clip(np.rint(uv[:, 1]).astype(np.int64), 1, h - 2)
    c = g[j, i].astype(np.float64)
    gxx = g[j, i + 1] + g[j, i - 1] - 2 * c
    gyy = g[j + 1, i] + g[j - 1, i] - 2 * c
    gxy = 0.25 * (g[j + 1, i + 1] + g[j - 1, i - 1] - g[j + 1, i - 1] - g[j - 1, i + 1])
    # eigenvector of [[gxx, gxy], [gxy, gyy]] for the smaller eigenvalue (ridge: strongly negative)
    theta = 0.5 * np.arctan2(2 * gxy, gxx - gyy)  # direction of the larger eigenvalue's vector
    nx, ny = -np.sin(theta), np.cos(theta)        # perpendicular: the smaller eigenvalue's vector
    return np.abs(nx) if axis == 0 else np.abs(ny)


def spot_pixel(image: np.ndarray, camera: CameraModel, cfg: ExtractionConfig = ExtractionConfig()) -> np.ndarray:
    """The dot-laser spot centre (2,) px, NaN if there is none: the brightest blob within
    ``spot_search_mm`` of the laser-plane origin, centroid of its pixels above threshold."""
    import cv2

    img = np.asarray(image)
    r = cfg.spot_search_mm
    box = camera.plane_to_pixel(np.array([[-r, -r], [r, -r], [r, r], [-r, r]], float))
    h, w = img.shape
    x0, y0 = np.clip(np.floor(box.min(axis=0)).astype(int), 0, [w, h])
    x1, y1 = np.clip(np.ceil(box.max(axis=0)).astype(int) + 1, 0, [w, h])
    roi = img[y0:y1, x0:x1].astype(np.float32)
    if roi.size == 0:
        return np.full(2, np.nan)
    sm = cv2.GaussianBlur(roi, (0, 0), 1.5)
    bg = float(np.median(sm[::2, ::2]))
    j, i = np.unravel_index(int(np.argmax(sm)), sm.shape)
    peak = float(sm[j, i]) - bg
    if peak < cfg.min_level:
        return np.full(2, np.nan)
    k = cfg.spot_window_px
    ja, jb, ia, ib = max(j - k, 0), min(j + k + 1, sm.shape[0]), max(i - k, 0), min(i + k + 1, sm.shape[1])
    win = roi[ja:jb, ia:ib] - bg
    wt = np.clip(win - cfg.spot_threshold_frac * peak, 0, None).astype(np.float64)
    s = wt.sum()
    if s <= 0:
        return np.full(2, np.nan)
    yy, xx = np.mgrid[ja:jb, ia:ib]
    return np.array([(wt * xx).sum() / s + x0, (wt * yy).sum() / s + y0])


def uniform_density(xy_mm: np.ndarray, max_per_mm: float, radius_mm: float = 0.5) -> np.ndarray:
    """Mask (N,) thinning points ``xy_mm`` (N, 2) to at most ``max_per_mm`` points per mm of stripe.

    The camera sees the ring in perspective, and where the stripe runs diagonally both row and column
    crossings measure it, so raw crossings are denser on some parts of the contour than on others;
    registration weighs every point alike, so an uneven density weighs those parts (and their wear)
    more and biases the pose. Point i, with ``n_i`` neighbours within ``radius_mm`` (a density of
    ``n_i / (2 radius)`` per mm along the stripe), is kept when ``frac(i * phi) < max_per_mm / density``
    (a deterministic low-discrepancy draw, phi the golden ratio)."""
    from scipy.spatial import cKDTree

    p = _as_points(xy_mm)
    n = cKDTree(p).query_ball_point(p, radius_mm, return_length=True)
    density = np.asarray(n, float) / (2.0 * radius_mm)
    return np.mod((np.arange(len(p)) + 1) * 0.6180339887498949, 1.0) < max_per_mm / np.maximum(density, 1e-9)


def _as_points(a) -> np.ndarray:
    a = np.asarray(a, float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {a.shape}")
    return a


def extract_frame(image: np.ndarray, camera: CameraModel, cfg: ExtractionConfig = ExtractionConfig(),
                  spot: bool = True) -> FrameExtraction:
    """Stripe points and spot of one frame, in laser-plane mm (see the module docstring)."""
    uv = stripe_pixels(image, cfg)
    if spot:
        # the spot's own pixels are no stripe: drop stripe crossings within its window
        sp = spot_pixel(image, camera, cfg)
        if np.all(np.isfinite(sp)) and len(uv):
            far = np.max(np.abs(uv - sp), axis=1) > cfg.spot_window_px + 2
            uv = uv[far]
    else:
        sp = np.full(2, np.nan)
    xy = camera.pixel_to_plane(uv) if len(uv) else np.zeros((0, 2))
    if cfg.max_points_per_mm > 0 and len(xy):
        keep = uniform_density(xy, cfg.max_points_per_mm, cfg.density_radius_mm)
        xy, uv = xy[keep], uv[keep]
    spot_mm = camera.pixel_to_plane(sp[None, :])[0] if np.all(np.isfinite(sp)) else np.full(2, np.nan)
    return FrameExtraction(xy, uv, spot_mm, sp)
