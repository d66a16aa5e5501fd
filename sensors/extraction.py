"""Ring-stripe and dot-laser spot extraction: pixels -> laser-plane millimetres.

**Stripe** (grey-gravity across the stripe, vectorised over the whole image):

1. smooth the image with a small Gaussian (``smooth_px``; symmetric, so the stripe centre stays put
   while speckle and noise are averaged);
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
   the same geometry without resampling the image (no interpolation bias, and much faster).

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
    smooth_px: float = 2.0
    threshold_frac: float = 0.3
    min_level: float = 25.0
    peak_percentile: float = 99.95
    min_run_px: int = 2
    max_run_px: int = 16
    min_weight_frac: float = 0.5
    max_cross_angle_deg: float = 55.0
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


def stripe_pixels(image: np.ndarray, cfg: ExtractionConfig = ExtractionConfig()) -> np.ndarray:
    """Sub-pixel stripe centres (N, 2) in distorted pixel coordinates (u = column, v = row) of a grey
    image (H, W). Row runs first, then column runs."""
    import cv2

    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"image must be grey with shape (H, W), got {img.shape}")
    g = cv2.GaussianBlur(img.astype(np.float32), (0, 0), cfg.smooth_px) if cfg.smooth_px > 0 else img.astype(np.float32)
    h, w = g.shape
    sub = g[::4, ::4]
    peak = float(np.percentile(sub, cfg.peak_percentile))
    thr = max(cfg.min_level, cfg.threshold_frac * peak)
    mask = g > thr
    mask[:, -1] = False  # runs never wrap from one row to the next
    mask[-1, :] = False
    ys, xs = np.nonzero(mask)
    wt = (g[ys, xs] - thr).astype(np.float64)
    # row runs: row-major order, consecutive linear index
    lin = ys.astype(np.int64) * w + xs
    cu, first, _ = _runs(lin, xs.astype(np.float64), wt, cfg)
    rows_uv = np.column_stack([cu, (first // w).astype(np.float64)])
    # column runs: column-major order
    order = np.lexsort((ys, xs))
    ys_c, xs_c = ys[order], xs[order]
    lin_c = xs_c.astype(np.int64) * h + ys_c
    cv_, first_c, _ = _runs(lin_c, ys_c.astype(np.float64), wt[order], cfg)
    cols_uv = np.column_stack([(first_c // h).astype(np.float64), cv_])
    # keep a crossing only where the run really crosses the stripe: the ridge normal (eigenvector of
    # the Hessian's most negative eigenvalue, as in Steger's method) must be within
    # ``max_cross_angle_deg`` of the run direction. Otherwise speckle breaks a run *along* the stripe
    # into short fragments whose across-stripe coordinate is an integer row/column (a bias of up to
    # half a pixel).
    cos_min = np.cos(np.deg2rad(cfg.max_cross_angle_deg))
    keep_r = _normal_component(g, rows_uv, axis=0) >= cos_min
    keep_c = _normal_component(g, cols_uv, axis=1) >= cos_min
    return np.vstack([rows_uv[keep_r], cols_uv[keep_c]])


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
    spot_mm = camera.pixel_to_plane(sp[None, :])[0] if np.all(np.isfinite(sp)) else np.full(2, np.nan)
    return FrameExtraction(xy, uv, spot_mm, sp)
