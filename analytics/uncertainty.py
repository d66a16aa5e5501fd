"""The 95 % uncertainty of the figures that follow from the registered poses (issue 18 item 5).

The registration states each frame's pose with its 95 % uncertainty
(:class:`~analytics.registration_types.RegistrationResult`: ``tx_u95_um``, ``ty_u95_um``,
``roll_u95_rad``, and ``ty_split_bound_um``, the part of ``ty_u95_um`` that the data cannot separate
from uneven rail wear). Everything here propagates them (GUM, first order, coverage factor
``K95 = 1.96``); ``docs/accuracy.md#uncertainty`` has the equations.

- **Random and systematic.** ``ty_split_bound_um`` = ``b`` is systematic: one unknown offset shared
  by all frames of a run (fully correlated along z, at most ``b_f`` at frame f). The rest of ``ty``,
  ``sqrt(ty_u95^2 - b^2)``, and all of ``tx`` and ``roll`` are random from frame to frame, the three
  taken as uncorrelated (the registration states no covariances).
- **A cell** (frame f, contour position s, median of n points, point noise sigma_f): a pose error
  (dtx, dty, droll) moves the cell along the outward normal n(s) by
  ``n_x dtx + n_y dty + (r(s) x n(s)) droll`` (r the design point), so
  ``u95 = sqrt(K95^2 (c_med^2 sigma_f^2 / n + (n_x u_tx)^2 + (n_y u_ty,rand)^2 + ((r x n) u_roll)^2)
  + (n_y b_f)^2)`` with u the standard uncertainties (u95 / K95) and ``c_med = 1.2533`` (the median's
  standard error over the mean's, :data:`analytics.findings.MEDIAN_SE`).
- **A region's mean** over N cells: point noise averages down over all cells; the random pose part
  of a frame is shared by that frame's cells (it adds coherently within a frame) and averages down
  over frames; the systematic part does not average down at all: ``|sum n_y b_f| / N``.
- **Straightness** (eq. 8, ``side = lambda c_b + (1 - lambda) c_a - c_n`` of the registered spot):
  random per-frame parts through the weights of the frame and of the chord's end frames (eq. 8a:
  the pose's, plus the spot's own noise, the second-difference scatter of the registered reflector
  point along the run, which the bore's bow does not reach); the systematic ty offset cancels in the
  chord where ``b`` is the same along the bore, and what is left is ``|lambda b_b + (1 - lambda) b_a - b_n|``
  (``b_a``, ``b_b`` the ends' weighted bounds).

Without a stated pose uncertainty the figures are NaN (unknown), never a noise-only figure dressed as
the whole. Pure functions of arrays; no I/O.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DegenerateFitError
from .findings import MEDIAN_SE
from .straightness import chord

__all__ = ["K95", "PoseUncertainty", "CellUncertainty", "pose_sensitivity", "cell_uncertainty",
           "frame_point_sigma_um", "frame_noise_um", "with_uncertainty", "region_mean_u95", "straightness_u95",
           "change_u95_um", "within_u95", "second_difference_sigma", "mad_bias_factor", "MAD_MEDIAN_BIAS"]

#: coverage factor of a 95 % interval of a normal distribution
K95 = 1.959963984540054


def _arr(v, f: int, name: str) -> np.ndarray:
    a = np.zeros(f) if v is None else np.asarray(v, float).ravel()
    if a.shape != (f,):
        raise ValueError(f"{name} must have shape ({f},), got {a.shape}")
    return a


@dataclass(frozen=True)
class PoseUncertainty:
    """Per frame (F,): standard (1 sigma) uncertainties of the random parts, ``tx_um``,
    ``ty_um`` (random part of ty only) and ``roll_rad``, and ``split_u95_um``, the systematic ty bound
    (95 %, not divided: it is a bound, shared by all frames)."""

    tx_um: np.ndarray
    ty_um: np.ndarray
    roll_rad: np.ndarray
    split_u95_um: np.ndarray

    @classmethod
    def from_u95(cls, tx_u95_um, ty_u95_um, roll_u95_rad, ty_split_bound_um=None) -> "PoseUncertainty":
        """From the registration's 95 % figures; ``ty_u95_um`` is the whole of ty's uncertainty, of
        which ``ty_split_bound_um`` (default 0) is systematic (clipped to ``ty_u95_um``)."""
        tx = np.abs(np.asarray(tx_u95_um, float).ravel())
        f = tx.size
        ty = np.abs(_arr(ty_u95_um, f, "ty_u95_um"))
        roll = np.abs(_arr(roll_u95_rad, f, "roll_u95_rad"))
        b = np.minimum(np.abs(_arr(ty_split_bound_um, f, "ty_split_bound_um")), ty)
        return cls(tx / K95, np.sqrt(np.maximum(ty ** 2 - b ** 2, 0.0)) / K95, roll / K95, b)

    @classmethod
    def from_registration(cls, reg) -> "PoseUncertainty | None":
        """The registration's stated uncertainty, or None when it states none."""
        if not reg.uncertainty_stated:
            return None
        return cls.from_u95(reg.tx_u95_um, reg.ty_u95_um, reg.roll_u95_rad, reg.ty_split_bound_um)


def pose_sensitivity(point_mm, normal) -> np.ndarray:
    """(N, 3): how far (um) design contour points ``point_mm`` (N, 2) with outward normals ``normal``
    (N, 2) move along the normal per um of tx, per um of ty and per rad of roll: ``n_x``, ``n_y``,
    ``1000 (r x n)`` (``BoreProfile.point_at`` gives both; ``ContourBins`` holds them per bin)."""
    r, n = np.asarray(point_mm, float).reshape(-1, 2), np.asarray(normal, float).reshape(-1, 2)
    return np.stack([n[:, 0], n[:, 1], 1000.0 * (r[:, 0] * n[:, 1] - r[:, 1] * n[:, 0])], axis=1)


@dataclass(frozen=True)
class CellUncertainty:
    """Per cell (K,) of a deviation grid: ``noise_um`` (standard uncertainty of the cell's median from
    the point noise), ``pose_um`` (K, 3) the signed standard contributions of the random tx, ty, roll
    of its frame, ``systematic_um`` the signed shift the split bound gives it (95 %), and ``u95_um``."""

    frame_pos: np.ndarray
    noise_um: np.ndarray
    pose_um: np.ndarray
    systematic_um: np.ndarray
    u95_um: np.ndarray


def frame_point_sigma_um(noise_um, fallback_um: float | None = None) -> np.ndarray:
    """Each frame's point sigma (F,): its measured noise (``analytics.quality``: the robust spread of
    its points about their cells' levels); frames without one take ``fallback_um`` (the run's
    stated sensor noise) or else the run's median."""
    s = np.asarray(noise_um, float).copy()
    bad = ~np.isfinite(s)
    if bad.any():
        fill = fallback_um if fallback_um is not None else (np.nanmedian(s) if (~bad).any() else np.nan)
        s[bad] = fill
    return s


def cell_uncertainty(frame_pos, sensitivity, n_points, pose: PoseUncertainty | None,
                     point_sigma_um) -> CellUncertainty:
    """The uncertainty of K cells (``frame_pos``, ``n_points`` (K,), ``sensitivity`` (K, 3) from
    :func:`pose_sensitivity` at each cell's contour position) of frames with ``point_sigma_um`` (F,)
    and the pose uncertainty ``pose`` (None: not stated, ``u95_um`` NaN)."""
    fpos = np.asarray(frame_pos, np.int64)
    k = fpos.size
    n = np.maximum(np.asarray(n_points, float), 1.0)
    noise = MEDIAN_SE * np.asarray(point_sigma_um, float)[fpos] / np.sqrt(n)
    if pose is None:
        nan = np.full(k, np.nan)
        return CellUncertainty(fpos, noise, np.full((k, 3), np.nan), nan, nan.copy())
    g = np.asarray(sensitivity, float).reshape(k, 3)
    u = np.stack([pose.tx_um, pose.ty_um, pose.roll_rad], axis=1)[fpos]
    contrib = g * u
    sys = g[:, 1] * pose.split_u95_um[fpos]
    u95 = np.sqrt(K95 ** 2 * (noise ** 2 + (contrib ** 2).sum(axis=1)) + sys ** 2)
    return CellUncertainty(fpos, noise, contrib, sys, u95)


#: 1 / median of ``1.4826 MAD`` of n normal points about their median, in sigmas, for n = 2..15
#: (measured: 400,000 samples of each n, NumPy, seed 0); n > 15: ``n / (n - 1.2)``. A cell's spread of
#: 6 points reads 0.79 sigma at the median, so the frame's median spread is scaled back by these.
MAD_MEDIAN_BIAS = {2: 1.410, 3: 1.868, 4: 1.491, 5: 1.340, 6: 1.266, 7: 1.211, 8: 1.179, 9: 1.151, 10: 1.134,
                   11: 1.118, 12: 1.108, 13: 1.096, 14: 1.089, 15: 1.081}


def mad_bias_factor(n_points) -> np.ndarray:
    """:data:`MAD_MEDIAN_BIAS` of each count (N,) (NaN below 2 points: no spread)."""
    n = np.asarray(n_points, float)
    table = np.array([np.nan, np.nan] + [MAD_MEDIAN_BIAS[k] for k in range(2, 16)])
    big = n / np.maximum(n - 1.2, 1e-9)
    return np.where(n > 15, big, table[np.clip(n, 0, 15).astype(np.int64)])


def frame_noise_um(grid) -> np.ndarray:
    """Each frame's point sigma (F,): the median over its usable cells of their spread, each scaled
    by :func:`mad_bias_factor` of its point count (the spread of a few points reads low); NaN
    without cells. (:func:`analytics.quality.registration_quality`'s ``noise_um`` is the same median
    unscaled.)"""
    use = grid.usable & (np.asarray(grid.n_points) >= 2)
    if not use.any():
        return np.full(grid.n_frames, np.nan)
    scaled = np.asarray(grid.spread_um, float) * mad_bias_factor(grid.n_points)
    dense = np.sort(grid.dense(scaled, where=use), axis=1)  # NaN last
    k = np.isfinite(dense).sum(axis=1)
    rows = np.arange(dense.shape[0])
    lo, hi = np.maximum((k - 1) // 2, 0), np.maximum(k // 2, 0)
    return np.where(k > 0, 0.5 * (dense[rows, lo] + dense[rows, np.minimum(hi, dense.shape[1] - 1)]), np.nan)


def with_uncertainty(grid, registration, stated_noise_um: float | None = None):
    """``grid`` (a :class:`~analytics.deviation.DeviationGrid`) with its cells'
    :class:`CellUncertainty`: point sigma per frame from :func:`frame_noise_um` (else
    ``stated_noise_um``, else the run's median), the pose's from ``registration``."""
    from dataclasses import replace

    sigma = frame_point_sigma_um(frame_noise_um(grid), stated_noise_um)
    g = pose_sensitivity(grid.bins.point_mm, grid.bins.normal)[grid.bin]
    cu = cell_uncertainty(grid.frame_pos, g, grid.n_points, PoseUncertainty.from_registration(registration), sigma)
    return replace(grid, uncertainty=cu)


def region_mean_u95(cu: CellUncertainty, select: np.ndarray) -> tuple[float, float]:
    """(u95 of the mean, its systematic part) over the cells ``select`` (K,) bool: point noise
    averages over cells, a frame's random pose error adds coherently over its cells and averages
    over frames, the systematic part does not average (module docstring). NaN without cells."""
    sel = np.asarray(select, bool)
    m = int(sel.sum())
    if m == 0:
        return float("nan"), float("nan")
    fpos = cu.frame_pos[sel]
    var_noise = float((cu.noise_um[sel] ** 2).sum())
    n_f = int(fpos.max()) + 1
    var_pose = sum(float((np.bincount(fpos, weights=cu.pose_um[sel, j], minlength=n_f) ** 2).sum()) for j in range(3))
    sys = abs(float(cu.systematic_um[sel].sum())) / m
    return float(np.sqrt(K95 ** 2 * (var_noise + var_pose) / m ** 2 + sys ** 2)), sys


def second_difference_sigma(z_mm: np.ndarray, values: np.ndarray) -> float:
    """Robust standard deviation of the frame-to-frame noise of ``values`` (F,) along z (F,) mm: each
    valid value against the straight line through its two valid neighbours,
    ``d_n = v_n - (w_n v_(n-1) + (1 - w_n) v_(n+1))``, ``w_n = (z_(n+1) - z_n) / (z_(n+1) - z_(n-1))``,
    scaled by ``sqrt(1 + w_n^2 + (1 - w_n)^2)`` (so ``d`` has the noise's sigma for independent noise)
    and taken as ``1.4826 median |d|``. A smooth trend (the bore's bow) drops out to its curvature over
    two steps. Unlike the scatter about a running median, which holds the frame itself and so reads
    10-40 % low, this is unbiased for normal noise. 0.0 with fewer than 3 valid frames."""
    z = np.asarray(z_mm, float)
    v = np.asarray(values, float)
    ok = np.flatnonzero(np.isfinite(z) & np.isfinite(v))
    if ok.size < 3:
        return 0.0
    ok = ok[np.argsort(z[ok], kind="stable")]
    zz, vv = z[ok], v[ok]
    span = zz[2:] - zz[:-2]
    w = np.divide(zz[2:] - zz[1:-1], span, out=np.full(span.size, 0.5), where=span > 0)
    d = (vv[1:-1] - (w * vv[:-2] + (1 - w) * vv[2:])) / np.sqrt(1 + w ** 2 + (1 - w) ** 2)
    return float(1.482602218505602 * np.median(np.abs(d)))


def straightness_u95(z_mm, spot_xy_mm, roll_rad, t_mm, pose: PoseUncertainty | None,
                     end_frames: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """95 % uncertainty (um, (F,) each) of eq. 8a's ``side_um`` and ``arch_um`` (``end_frames`` at each
    end, :func:`analytics.straightness.chord`) from the poses' and the spot's (module docstring); NaN
    where straightness is NaN or no uncertainty is stated.

    Frame n's figure is ``e_n - (1 - lambda_n) wa @ e[ia] - lambda_n wb @ e[ib]`` of the per-frame errors
    e, so its variance is ``sum_j C_nj^2 u_j^2`` with ``C = I - (1 - lambda) wa - lambda wb`` (the frame's
    own error counted once where it is one of the ends' frames)."""
    z = np.asarray(z_mm, float)
    spot = np.asarray(spot_xy_mm, float)
    roll = np.asarray(roll_rad, float)
    t = np.asarray(t_mm, float)
    f = z.size
    nan = np.full(f, np.nan)
    if pose is None:
        return nan, nan.copy()
    c, s = np.cos(roll), np.sin(roll)
    dx_droll = -(s * spot[:, 0] + c * spot[:, 1]) * 1000.0  # um per rad
    dy_droll = (c * spot[:, 0] - s * spot[:, 1]) * 1000.0
    # the spot's own noise (and whatever else scatters from frame to frame): the second-difference
    # scatter of the registered reflector point along the run, which the bore's smooth bow does not reach
    rp = np.c_[c * spot[:, 0] - s * spot[:, 1] + t[:, 0], s * spot[:, 0] + c * spot[:, 1] + t[:, 1]] * 1000.0
    scatter = [second_difference_sigma(z, rp[:, k]) for k in range(2)]
    ux = np.sqrt(pose.tx_um ** 2 + (dx_droll * pose.roll_rad) ** 2 + scatter[0] ** 2)
    uy = np.sqrt(pose.ty_um ** 2 + (dy_droll * pose.roll_rad) ** 2 + scatter[1] ** 2)
    b = pose.split_u95_um
    valid = np.isfinite(z) & np.isfinite(spot).all(axis=1) & np.isfinite(roll) & np.isfinite(t).all(axis=1)
    try:
        ch = chord(z, valid, end_frames)
    except DegenerateFitError:  # no chord: straightness itself is NaN (processing.straightness_run)
        return nan, nan.copy()
    # C restricted to the ends' frames (F, m): minus the chord's weights, plus 1 where n is that frame
    cols = np.unique(np.concatenate([ch.ia, ch.ib]))
    cmat = np.zeros((f, cols.size))
    cmat[:, np.searchsorted(cols, ch.ia)] -= np.outer(1 - ch.lam, ch.wa)
    cmat[:, np.searchsorted(cols, ch.ib)] -= np.outer(ch.lam, ch.wb)
    cmat[cols, np.arange(cols.size)] += 1.0
    own = ~np.isin(np.arange(f), cols)
    out = []
    for u, sys_b in ((ux, np.zeros(f)), (uy, b)):
        var = (cmat ** 2) @ (u[cols] ** 2) + np.where(own, u ** 2, 0.0)
        sys = np.abs((1 - ch.lam) * float(ch.wa @ sys_b[ch.ia]) + ch.lam * float(ch.wb @ sys_b[ch.ib]) - sys_b)
        out.append(np.where(valid, np.sqrt(K95 ** 2 * var + sys ** 2), np.nan))
    return out[0], out[1]


def change_u95_um(u95_a_um: float, u95_b_um: float) -> float:
    """95 % uncertainty of a change B - A between two runs' cells: ``sqrt(u95_A^2 + u95_B^2)`` (their
    errors independent; the systematic parts are kept whole, not assumed to cancel). NaN if either is."""
    return float(np.hypot(u95_a_um, u95_b_um))


def within_u95(value: float, reference: float, u95: float | None) -> bool:
    """Whether ``value`` is within its 95 % uncertainty of ``reference`` (a level, zero): a figure that
    cannot be told from it. False when no uncertainty is known."""
    return u95 is not None and bool(np.isfinite(u95)) and abs(float(value) - float(reference)) <= float(u95)
