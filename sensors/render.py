"""Synthetic camera images with known truth: checkerboards for calibration, and the trolley's frames
(ring stripe + dot-laser spot) rendered from the simulator's geometry: the *virtual trolley*.

Everything is vectorised: checkerboards are rendered by inverse-mapping supersampled pixels to the
board plane (distorted pixel -> normalized ray -> board), stripes by splatting dense samples of the
true surface curve (projected with ``cv2.projectPoints``, distortion included) bilinearly into the
pixel grid and blurring with the stripe's Gaussian cross-section (both steps preserve the centroid,
so the stripe's true centre is the projected curve).
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .camera import Board, CameraModel

IMAGE_SIZE = (1280, 1024)


def default_camera() -> CameraModel:
    """The virtual trolley's camera: 1280 x 1024 px, f = 1500 px, visible distortion, the laser
    plane 140 mm in front of it and tilted 25 deg (a ~100 mm field, ~0.09 mm per pixel)."""
    K = np.array([[1500.0, 0.0, 643.5], [0.0, 1500.0, 508.0], [0.0, 0.0, 1.0]])
    dist = np.array([-0.12, 0.06, 4e-4, -3e-4, 0.0])
    rvec = np.array([np.deg2rad(25.0), np.deg2rad(-4.0), np.deg2rad(1.5)])
    return CameraModel.from_pose(K, dist, IMAGE_SIZE, rvec, [0.5, -1.0, 140.0])


# ---------------------------------------------------------------------------- checkerboards
@lru_cache(maxsize=4)
def _normalized_grid(key: tuple, ss: int) -> np.ndarray:
    """Undistorted normalized coordinates of every sub-pixel sample (H*ss, W*ss, 2), cached per camera."""
    K = np.asarray(key[0]).reshape(3, 3)
    dist = np.asarray(key[1])
    w, h = key[2]
    off = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(w)[:, None] + off[None, :]).ravel()
    v = (np.arange(h)[:, None] + off[None, :]).ravel()
    uu, vv = np.meshgrid(u, v)
    cam = CameraModel(K, dist, np.eye(3), (w, h))
    n = cam.pixel_to_normalized(np.column_stack([uu.ravel(), vv.ravel()]))
    return n.reshape(h * ss, w * ss, 2).astype(np.float32)


def render_checkerboard(camera: CameraModel, board: Board, rvec, tvec, supersample: int = 3,
                        dark: float = 30.0, light: float = 220.0, background: float = 110.0,
                        border_squares: float = 1.0, blur_px: float = 0.0, noise: float = 0.0,
                        rng: np.random.Generator | None = None) -> np.ndarray:
    """A uint8 image (H, W) of ``board`` at pose (``rvec``, ``tvec`` mm, board frame -> camera) seen by
    ``camera`` (its K and distortion), anti-aliased by ``supersample`` x ``supersample`` samples per
    pixel. The board's inner corners are at ``board.object_points()``; it has a light border of
    ``border_squares`` squares around the outer squares."""
    import cv2

    key = (tuple(camera.K.ravel()), tuple(camera.dist), camera.image_size)
    n = _normalized_grid(key, supersample)
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
    Hb = np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, float).ravel()])  # board (x, y, 1) -> camera
    Hinv = np.linalg.inv(Hb)
    Hi = Hinv.astype(np.float32)
    nx, ny = n[..., 0], n[..., 1]
    w = Hi[2, 0] * nx + Hi[2, 1] * ny + Hi[2, 2]
    bx = (Hi[0, 0] * nx + Hi[0, 1] * ny + Hi[0, 2]) / w
    by = (Hi[1, 0] * nx + Hi[1, 1] * ny + Hi[1, 2]) / w
    sq = np.float32(board.square_mm)
    i = np.floor(bx / sq + 1.0)  # square index: corner (0,0) is between squares 0 and 1
    j = np.floor(by / sq + 1.0)
    on_squares = (i >= 0) & (i <= board.cols) & (j >= 0) & (j <= board.rows)
    on_board = ((bx >= -sq * (1 + border_squares)) & (bx <= sq * (board.cols + border_squares))
                & (by >= -sq * (1 + border_squares)) & (by <= sq * (board.rows + border_squares)))
    val = np.where(on_board, np.float32(light), np.float32(background))
    val = np.where(on_squares & ((i + j) % 2 == 0), np.float32(dark), val)
    val = np.where(w > 0, val, np.float32(background))
    h_px, w_px = camera.image_size[1], camera.image_size[0]
    img = val.reshape(h_px, supersample, w_px, supersample).mean(axis=(1, 3))
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    if noise > 0:
        img = img + (rng or np.random.default_rng(0)).normal(0, noise, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def calibration_views(n_views: int = 12, seed: int = 0):
    """Poses (rvec, tvec) of a board held at varied angles 170-230 mm in front of the camera."""
    rng = np.random.default_rng(seed)
    board = Board()
    cx, cy = 0.5 * board.cols * board.square_mm, 0.5 * board.rows * board.square_mm
    import cv2

    out = []
    for k in range(n_views):
        ax = np.deg2rad(rng.uniform(-30, 30))
        ay = np.deg2rad(rng.uniform(-30, 30))
        az = np.deg2rad(rng.uniform(-20, 20))
        R = cv2.Rodrigues(np.array([ax, 0.0, 0.0]))[0] @ cv2.Rodrigues(np.array([0.0, ay, 0.0]))[0] \
            @ cv2.Rodrigues(np.array([0.0, 0.0, az]))[0]
        dist = rng.uniform(150, 200)
        centre = np.array([rng.uniform(-40, 40), rng.uniform(-30, 30), dist])
        t = centre - R @ np.array([cx, cy, 0.0])
        out.append((cv2.Rodrigues(R)[0].ravel(), t))
    return out


def plane_target_pose(camera: CameraModel, board: Board, origin_mm=(-32.0, -20.0)):
    """The pose (rvec, tvec) of ``board`` lying in the laser plane of ``camera`` (its H), its first
    inner corner at ``origin_mm`` of the laser-plane frame, rows along +x_p."""
    import cv2

    H = camera.H / np.linalg.norm(camera.H[:, 0])
    if H[2, 2] < 0:
        H = -H
    r1, r2 = H[:, 0], H[:, 1]
    R = np.column_stack([r1, r2, np.cross(r1, r2)])
    t = H[:, 2] + R[:, :2] @ np.asarray(origin_mm, float)
    return cv2.Rodrigues(R)[0].ravel(), t


# ---------------------------------------------------------------------------- trolley frames
@dataclass(frozen=True)
class RenderConfig:
    """How the virtual trolley's camera sees the ring stripe and the spot.

    ``stripe_sigma_px``: Gaussian half-width of the stripe cross-section; ``blur_px``: optical blur;
    ``exposure``: peak stripe level (grey values; above 255 saturates); ``noise``: read noise (grey
    values RMS); ``speckle``: relative RMS of the multiplicative laser speckle (grain ``speckle_grain_px``);
    ``occlusion_deg``: a missing sector of the ring (angle about the profile centre; None = none);
    ``reflections``: stray reflections per frame (short weak stripe arcs inside the bore);
    ``spot_sigma_px``, ``spot_level``: the dot-laser spot; ``sample_px``: curve sample spacing."""

    stripe_sigma_px: float = 1.6
    blur_px: float = 0.5
    exposure: float = 230.0
    background: float = 6.0
    noise: float = 2.0
    speckle: float = 0.15
    speckle_grain_px: float = 1.0
    occlusion_deg: float | None = 7.0
    reflections: int = 2
    reflection_level: float = 0.35
    spot_sigma_px: float = 2.5
    spot_level: float = 200.0
    sample_px: float = 0.25


def _splat(img: np.ndarray, uv: np.ndarray, weight: np.ndarray) -> None:
    """Bilinear splat of weights at sub-pixel positions ``uv`` (N, 2) into ``img`` (H, W) in place."""
    h, w = img.shape
    u, v = uv[:, 0], uv[:, 1]
    i0 = np.floor(u).astype(np.int64)
    j0 = np.floor(v).astype(np.int64)
    fu, fv = u - i0, v - j0
    ok = (i0 >= 0) & (j0 >= 0) & (i0 < w - 1) & (j0 < h - 1)
    i0, j0, fu, fv, wt = i0[ok], j0[ok], fu[ok], fv[ok], weight[ok]
    flat = img.ravel()
    n = flat.size
    for di, dj, ww in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        flat += np.bincount((j0 + dj) * w + i0 + di, weights=wt * ww, minlength=n)


def render_frame(camera: CameraModel, curve_xy_mm: np.ndarray, spot_xy_mm, rng: np.random.Generator,
                 cfg: RenderConfig = RenderConfig(), occlusion_centre_deg: float | None = None,
                 curve_centre_mm=(0.0, 0.0)) -> np.ndarray:
    """One uint8 frame (H, W): the ring stripe along the closed laser-plane curve ``curve_xy_mm``
    (M, 2) mm (dense enough: resampled to ``cfg.sample_px``), the spot at ``spot_xy_mm`` (2,) mm
    (NaN: no spot), with the sensor effects of ``cfg``. Randomness from ``rng``."""
    import cv2

    w, h = camera.image_size
    pts = np.asarray(curve_xy_mm, float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
        raise ValueError(f"curve_xy_mm must have shape (M>=3, 2), got {pts.shape}")
    uv = camera.plane_to_pixel(pts)
    closed = np.vstack([uv, uv[:1]])
    seg = np.diff(closed, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    # resample uniformly in pixels so the splat density (and hence the stripe level) is even
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    n_s = int(np.ceil(cum[-1] / cfg.sample_px))
    t = (np.arange(n_s) + rng.uniform()) * cum[-1] / n_s
    k = np.clip(np.searchsorted(cum, t, side="right") - 1, 0, len(seg) - 1)
    f = (t - cum[k]) / np.maximum(seg_len[k], 1e-12)
    suv = closed[k] + f[:, None] * seg[k]
    spts = pts[k] + f[:, None] * (np.vstack([pts[1:], pts[:1]])[k] - pts[k])
    keep = np.ones(n_s, bool)
    if cfg.occlusion_deg and occlusion_centre_deg is not None:
        ang = np.rad2deg(np.arctan2(spts[:, 1] - curve_centre_mm[1], spts[:, 0] - curve_centre_mm[0]))
        keep &= np.abs(np.mod(ang - occlusion_centre_deg + 180, 360) - 180) > 0.5 * cfg.occlusion_deg
    line = np.zeros((h, w), np.float64)
    step = cum[-1] / n_s
    _splat(line, suv[keep], np.full(keep.sum(), step))
    # stray reflections: short, weaker arcs displaced inwards (specular glints off the wall)
    for _ in range(cfg.reflections):
        c = rng.integers(n_s)
        length = int(rng.uniform(20, 80) / step)
        idx = (c + np.arange(length)) % n_s
        centre_px = camera.plane_to_pixel(np.asarray([curve_centre_mm], float))[0]
        d = suv[idx] - centre_px
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        _splat(line, suv[idx] - d * rng.uniform(8, 25), np.full(idx.size, step * cfg.reflection_level))
    sigma = float(np.hypot(cfg.stripe_sigma_px, cfg.blur_px))
    # a unit-density line blurred by a Gaussian peaks at 1 / (sqrt(2 pi) sigma)
    stripe = cv2.GaussianBlur(line.astype(np.float32), (0, 0), sigma) * np.float32(np.sqrt(2 * np.pi) * sigma)
    if cfg.speckle > 0:
        sp = rng.standard_normal((h, w), dtype=np.float32)
        if cfg.speckle_grain_px > 0:
            sp = cv2.GaussianBlur(sp, (0, 0), cfg.speckle_grain_px)
            sp *= np.float32(1.0 / max(float(sp.std()), 1e-6))
        stripe *= np.clip(1.0 + np.float32(cfg.speckle) * sp, 0.0, None)
    img = np.float32(cfg.background) + np.float32(cfg.exposure) * stripe
    spot = np.asarray(spot_xy_mm, float).ravel()
    if spot.size == 2 and np.all(np.isfinite(spot)):
        suv_spot = camera.plane_to_pixel(spot[None, :])[0]
        r = int(np.ceil(5 * cfg.spot_sigma_px))
        cx, cy = int(round(suv_spot[0])), int(round(suv_spot[1]))
        x0, x1, y0, y1 = max(cx - r, 0), min(cx + r + 1, w), max(cy - r, 0), min(cy + r + 1, h)
        if x0 < x1 and y0 < y1:
            xx = np.arange(x0, x1, dtype=np.float32)[None, :] - np.float32(suv_spot[0])
            yy = np.arange(y0, y1, dtype=np.float32)[:, None] - np.float32(suv_spot[1])
            img[y0:y1, x0:x1] += np.float32(cfg.spot_level) * np.exp(-(xx * xx + yy * yy) / np.float32(2 * cfg.spot_sigma_px ** 2))
    if cfg.noise > 0:
        img += np.float32(cfg.noise) * rng.standard_normal((h, w), dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def true_curve_plane_mm(sim, row: int, spacing_mm: float = 0.05) -> np.ndarray:
    """The true bore surface of frame ``row`` of a SimulatedRun, in its laser-plane frame (M, 2) mm,
    sampled every ``spacing_mm`` along the contour (design point + deviation along the outward normal,
    then the frame's true pose inverted: ``p_plane = R(-roll) (p_bore - t)``)."""
    prof = sim.launcher.profile
    tr = sim.truth
    s = np.arange(0.0, prof.perimeter_mm, spacing_mm)
    q, nrm = prof.point_at(s)
    dev = sim.launcher.deviation_mm(s, tr.z_mm[row], sim.shots, tr.extra_pits, tr.foreign_body)
    p = q + dev[:, None] * nrm
    c, sn = np.cos(tr.roll_rad[row]), np.sin(tr.roll_rad[row])
    dx, dy = p[:, 0] - tr.tx_mm[row], p[:, 1] - tr.ty_mm[row]
    return np.column_stack([c * dx + sn * dy, -sn * dx + c * dy])


def render_run_frames(sim, camera: CameraModel, rng: np.random.Generator, cfg: RenderConfig = RenderConfig(),
                      rows=None):
    """Yield (row, image) for frames of a SimulatedRun: the virtual trolley's camera images, with the
    spot at the run's (noisy) spot position and the occluded sector at a fixed angle per run."""
    rows = range(len(sim.frames["frame"])) if rows is None else rows
    occ = float(rng.uniform(-180, 180))
    centre = tuple(np.asarray(sim.launcher.profile.centroid, float))
    for r in rows:
        curve = true_curve_plane_mm(sim, r)
        spot = (sim.frames["spot_x_mm"][r], sim.frames["spot_y_mm"][r])
        tr = sim.truth
        c, sn = np.cos(tr.roll_rad[r]), np.sin(tr.roll_rad[r])
        dx, dy = centre[0] - tr.tx_mm[r], centre[1] - tr.ty_mm[r]
        yield r, render_frame(camera, curve, spot, rng, cfg, occ, (c * dx + sn * dy, -sn * dx + c * dy))
