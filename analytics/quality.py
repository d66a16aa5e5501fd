"""Registration quality that measures misregistration and noise, not wear.

The registration's own figure, the trimmed RMS residual ``rms_um``, is the distance of the points to
the *design* contour, so it grows with wear (median 5.4 um new, 28 um at 1,800 shots) and cannot
tell a worn bore from a badly registered one. Two figures that wear does not move instead:

**Pose consistency along the bore** (``pose_jump_um``, per frame). The bore's surface changes slowly
along z compared with the trolley's step (wear, deposits, ablation bands vary over tens of mm to
metres), so each frame's deviation profile should agree, bin by bin, with its neighbours' (the
median of the ``neighbours`` frames on each side). A frame whose pose is wrong by a small rigid
motion (dtx, dty, droll) has every cell moved by ``1000 * n_b . (dt + droll * (-y_b, x_b))`` um
(``n_b`` the outward normal and ``(x_b, y_b)`` the design point of bin b) relative to its neighbours.
So the rigid motion is estimated per frame by least squares on the residuals to the neighbours'
median, twice re-fitted without the cells beyond ``reject_sigma`` robust sigmas (a pit or the end of a
foreign body, which the neighbours do not share), and expressed like the pose error of the
acceptance figures: ``pose_jump_um = 1000 |dt| + lever_mm * 1000 |droll|`` (offset + 40 mm x roll).
Wear is common to neighbours 6 mm apart and cancels; what remains on a good run is the frames' own
pose errors (a few um) and the cells' noise (~0.5 um after the fit over ~240 cells). A frame
perturbed by 50 um / 1 mrad reads 50-90 um. This figure is blind to an error shared by all frames;
the trolley's real roll and shift do not enter it (they are registered out), only misregistration.

**Noise** (``noise_um``, per frame): the median over the frame's cells of their spread about their
own level (``DeviationGrid.spread_um``: 1.4826 x MAD of the points in a cell about its median). A
cell's level absorbs any wear, so this is the point noise plus the surface's slope across a bin
(~8 um here, +1 um at 3,000 shots); it rises with a noisy sensor, a smeared stripe, or a design
profile whose shape does not match the surface.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .deviation import DeviationGrid
from .errors import ConfigError

__all__ = ["QualityConfig", "RegistrationQuality", "registration_quality", "neighbour_median"]


@dataclass(frozen=True)
class QualityConfig:
    """Settings of :func:`registration_quality` (see the module docstring)."""

    neighbours: int = 2
    lever_mm: float = 40.0
    min_cells: int = 20
    reject_sigma: float = 4.0
    reject_floor_um: float = 10.0
    refits: int = 2
    exclude_jump_um: float = 30.0
    max_excluded_fraction: float = 0.25

    def __post_init__(self):
        if self.neighbours < 1 or self.min_cells < 3 or self.refits < 0:
            raise ConfigError("expected neighbours >= 1, min_cells >= 3, refits >= 0", field="quality")


@dataclass(frozen=True)
class RegistrationQuality:
    """Per frame (F,): ``noise_um``; the rigid motion of the frame relative to its neighbours
    ``jump_tx_mm``, ``jump_ty_mm``, ``jump_roll_rad`` and its size ``pose_jump_um``; ``n_cells`` the
    cells the fit kept (NaN / 0 where a frame has too few cells)."""

    noise_um: np.ndarray
    jump_tx_mm: np.ndarray
    jump_ty_mm: np.ndarray
    jump_roll_rad: np.ndarray
    pose_jump_um: np.ndarray
    n_cells: np.ndarray

    def inconsistent(self, max_pose_jump_um: float) -> np.ndarray:
        """Positions of the frames whose pose jump exceeds ``max_pose_jump_um``."""
        with np.errstate(invalid="ignore"):
            return np.flatnonzero(self.pose_jump_um > max_pose_jump_um)


def _nanmedian(a: np.ndarray, axis: int) -> np.ndarray:
    """NaN-ignoring median along ``axis`` (NaN where all are NaN): one sort, NaNs last (5-10x
    faster than ``np.nanmedian`` on these shapes)."""
    srt = np.sort(a, axis=axis)
    n = np.isfinite(srt).sum(axis=axis, keepdims=True)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0), axis=axis)
    hi = np.take_along_axis(srt, np.maximum(n // 2, 0), axis=axis)
    out = np.squeeze(0.5 * (lo + hi), axis=axis)
    return np.where(np.squeeze(n, axis=axis) > 0, out, np.nan)


def neighbour_median(dense: np.ndarray, neighbours: int) -> np.ndarray:
    """Per frame and bin (F, B): the median of the ``neighbours`` frames on each side (not the frame
    itself), NaN-aware; frames are in bore order."""
    f = dense.shape[0]
    stack = np.full(dense.shape + (2 * neighbours,), np.nan)  # the small axis last: a fast sort
    for i, d in enumerate([d for j in range(1, neighbours + 1) for d in (-j, j)]):
        if abs(d) >= f:
            continue
        if d < 0:
            stack[-d:, :, i] = dense[:f + d]
        else:
            stack[:f - d, :, i] = dense[d:]
    return _nanmedian(stack, 2)


def _rigid_fit(r: np.ndarray, a: np.ndarray, config: QualityConfig):
    """Per frame, the rigid motion x (F, 3) whose cell pattern ``x @ a.T`` best fits the residuals
    ``r`` (F, B) (robust re-fits), and the number of cells kept (F,)."""
    f = r.shape[0]
    ok = np.isfinite(r)
    r0 = np.where(ok, r, 0.0)
    w = ok.astype(float)
    aa = np.ascontiguousarray((a[:, :, None] * a[:, None, :]).reshape(-1, 9))
    at = np.ascontiguousarray(a.T)
    x = np.full((f, 3), np.nan)
    for it in range(config.refits + 1):
        # sums over the cells without BLAS (small products: BLAS's thread start-up costs more here)
        nm = np.stack([(w * aa[:, k]).sum(1) for k in range(9)], axis=1).reshape(f, 3, 3)
        wr = w * r0
        rhs = np.stack([(wr * a[:, k]).sum(1) for k in range(3)], axis=1)
        good = w.sum(1) >= config.min_cells
        good[good] = np.linalg.cond(nm[good]) < 1e10
        x = np.full((f, 3), np.nan)
        if good.any():
            x[good] = np.linalg.solve(nm[good], rhs[good][..., None])[..., 0]
        if it == config.refits:
            break
        xx = np.nan_to_num(x)
        e = np.abs(r0 - xx[:, 0:1] * at[0] - xx[:, 1:2] * at[1] - xx[:, 2:3] * at[2])
        scale = _nanmedian(np.where(ok, e, np.nan), 1) if f else np.zeros(0)
        limit = np.maximum(config.reject_sigma * 1.4826 * np.nan_to_num(scale), config.reject_floor_um)
        w = (ok & (e <= limit[:, None])).astype(float)
    return x, w.sum(1).astype(np.int64)


def registration_quality(grid: DeviationGrid, config: QualityConfig = QualityConfig()) -> RegistrationQuality:
    """Noise and pose consistency of every frame of ``grid`` (frames in bore order; the cells used
    are :attr:`DeviationGrid.usable`). The consistency is fitted twice: the second time the frames
    the first fit found inconsistent (jump above ``exclude_jump_um``) are left out of their
    neighbours' reference, so one misregistered frame does not make its neighbours look wrong.
    The result is memoised on ``grid`` (the run checks and the stored tables both ask for it)."""
    memo = grid.__dict__.get("_quality_memo")
    if memo is not None and memo[0] == config and memo[1] is grid.event:
        return memo[2]
    use = grid.usable
    dense = grid.dense(where=use)
    f = grid.n_frames
    spread = grid.dense(grid.spread_um, where=use)
    noise = _nanmedian(spread, 1) if f else np.zeros(0)
    n, p = grid.bins.normal, grid.bins.point_mm
    a = 1000.0 * np.stack([n[:, 0], n[:, 1], -p[:, 1] * n[:, 0] + p[:, 0] * n[:, 1]], axis=1)  # (B, 3)

    def size(x):
        return 1000.0 * np.hypot(x[:, 0], x[:, 1]) + config.lever_mm * 1000.0 * np.abs(x[:, 2])

    x, kept = _rigid_fit(dense - neighbour_median(dense, config.neighbours), a, config)
    with np.errstate(invalid="ignore"):
        bad = size(x) > config.exclude_jump_um
    if bad.any() and bad.mean() <= config.max_excluded_fraction:  # else the run as a whole is inconsistent
        ref = dense.copy()
        ref[bad] = np.nan
        x, kept = _rigid_fit(dense - neighbour_median(ref, config.neighbours), a, config)
    result = RegistrationQuality(noise, x[:, 0], x[:, 1], x[:, 2], size(x), kept)
    grid.__dict__["_quality_memo"] = (config, grid.event, result)
    return result
