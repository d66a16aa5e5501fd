"""Fine registration (the method's section 3, eq. 22-28): trimmed ICP from the coarse pose.

Each iteration pairs every point with its closest design-contour point (analytic, on lines and
arcs), keeps the ``overlap`` fraction with the smallest distances (default 0.75: pairs beyond the
third quartile are trimmed, found by selection, not a sort), evaluates the trimmed RMS
``J = sqrt(sum_kept d_i^2 / N_kept)`` (eq. 25), stops when ``J_prev - J < tol_um`` (default 0.1 um,
the method's threshold), and otherwise moves the frame:

- ``method="p2l"`` (the default): one Gauss-Newton step on the point-to-line residuals
  ``r_i = (R p_i + t - q_i) . n_i`` of the kept pairs (n_i the design normal);
- ``method="tricp"``: the method's point-to-point TrICP, the closed-form least-squares rigid motion
  of the kept pairs (eq. 26-28);
- ``method="icp"``: plain point-to-point ICP, nothing trimmed (for comparison).

Stopping. Point-to-point ICP converges linearly: with 8-10 um point noise the decrease of J falls
below 0.1 um while the pose is still several um away (measured at 600 shots: pose error p99
11.6 um with the method's rule alone, 5.8 um when a frame also has to have stopped moving). So for
``tricp`` and ``icp`` the default ``step_rule="auto"`` adds a second condition: the last step moved
no point of the design contour by more than ``step_tol_um`` (0.1 um). Gauss-Newton converges in
2-3 steps, and there the method's rule alone is both faster and more accurate: on a worn bore the
trimmed objective has a shallow slope towards the wear (the trimmed set shifts as the frame moves),
and iterating on creeps the pose along it (833-frame runs at 600 shots: p99 7.6 um with the method's
rule, 14.4 um with the step rule). ``step_rule="on"``/``"off"`` force either.

:func:`fine_register` dispatches on ``config.engine`` between :func:`fine_register_compiled`
(kernels of :mod:`analytics._kernels.fine`) and the NumPy reference :func:`fine_register_reference`:
same signature, same result tuple.
"""
from __future__ import annotations

import numpy as np

from ._kernels import batch_kernel, by_engine
from ._kernels.layout import FINE_P2L, FINE_P2P
from .frames import PaddedFrames, apply_pose
from .profile import BoreProfile
from .registration_types import RegistrationConfig

__all__ = ["fine_register", "fine_register_compiled", "fine_register_reference", "r_max_mm"]


def _rigid_2d(p: np.ndarray, q: np.ndarray, w: np.ndarray):
    """Least-squares rigid motion q ~ R(theta) p + t per frame (eq. 26-28).

    p, q (F, M, 2), w (F, M) 0/1. Returns theta (F,), t (F, 2)."""
    n = w.sum(axis=1)
    pm = (p * w[..., None]).sum(axis=1) / n[:, None]
    qm = (q * w[..., None]).sum(axis=1) / n[:, None]
    pc = (p - pm[:, None]) * w[..., None]
    qc = q - qm[:, None]
    sxx = (pc[..., 0] * qc[..., 0]).sum(1)
    sxy = (pc[..., 0] * qc[..., 1]).sum(1)
    syx = (pc[..., 1] * qc[..., 0]).sum(1)
    syy = (pc[..., 1] * qc[..., 1]).sum(1)
    theta = np.arctan2(sxy - syx, sxx + syy)
    c, s = np.cos(theta), np.sin(theta)
    t = qm - np.stack([c * pm[:, 0] - s * pm[:, 1], s * pm[:, 0] + c * pm[:, 1]], axis=1)
    return theta, t


def _gauss_newton_p2l(p: np.ndarray, q: np.ndarray, n: np.ndarray, w: np.ndarray):
    """One Gauss-Newton step of point-to-line ICP per frame.

    Minimises sum w ((R(theta) p + t - q) . n)^2 linearised at theta = 0, t = 0: the residual
    r = (p - q) . n has the Jacobian [p_x n_y - p_y n_x, n_x, n_y] in (theta, t_x, t_y).
    p, q, n (F, M, 2), w (F, M). Returns theta (F,), t (F, 2)."""
    jac = np.stack([p[..., 0] * n[..., 1] - p[..., 1] * n[..., 0], n[..., 0], n[..., 1]], axis=-1)
    r = np.sum((p - q) * n, axis=-1)
    jw = jac * w[..., None]
    h = np.einsum("fmi,fmj->fij", jw, jac)
    g = np.einsum("fmi,fm->fi", jw, r)
    step = np.linalg.solve(h, -g[..., None])[..., 0]
    return step[:, 0], step[:, 1:]


def r_max_mm(profile: BoreProfile) -> float:
    """Bound on |p| over the design contour, for the step size of a rigid motion (cached)."""
    if "r_max" not in profile.cache:
        profile.cache["r_max"] = float(np.abs(profile.sample(1.0)[0]).max() * np.sqrt(2))
    return profile.cache["r_max"]


def fine_register(frames: PaddedFrames, profile: BoreProfile, roll0: np.ndarray, t0: np.ndarray,
                  config: RegistrationConfig = RegistrationConfig()):
    """Trimmed ICP (eq. 22-28) from the start poses ``roll0`` (F,), ``t0`` (F, 2).

    Returns roll (F,), t (F, 2), rms_um (F,), iterations (F,), converged (F,). ``config.engine``
    picks the compiled kernel (``"numba"``, parallel over frames) or the NumPy reference.
    """
    run = by_engine(config.engine, fine_register_compiled, fine_register_reference, "registration.engine")
    return run(frames, profile, roll0, t0, config)


def fine_register_compiled(frames: PaddedFrames, profile: BoreProfile, roll0: np.ndarray, t0: np.ndarray,
                           config: RegistrationConfig = RegistrationConfig()):
    """:func:`fine_register` by the compiled kernel (parallel over frames from PARALLEL_MIN_FRAMES)."""
    overlap = 1.0 if config.method == "icp" else config.overlap
    mode = FINE_P2L if config.method == "p2l" else FINE_P2P
    kernel = batch_kernel("fine", "fine_batch", frames.n_frames)
    # contiguous float64 inputs, so that every call matches the one cached signature
    return kernel(np.ascontiguousarray(frames.xy), frames.counts.astype(np.int64),
                  np.ascontiguousarray(roll0, dtype=float), np.ascontiguousarray(t0, dtype=float).reshape(-1, 2),
                  profile.segment_table, mode, float(overlap), float(config.tol_um),
                  float(config.effective_step_tol_um), int(config.max_iterations), r_max_mm(profile))


def fine_register_reference(frames: PaddedFrames, profile: BoreProfile, roll0: np.ndarray,
                            t0: np.ndarray, config: RegistrationConfig = RegistrationConfig()):
    """NumPy reference of :func:`fine_register`: batched over frames, shrinking the active set."""
    f = frames.n_frames
    roll = np.array(roll0, dtype=float)
    t = np.array(t0, dtype=float).reshape(f, 2)
    rms = np.full(f, np.nan)
    iters = np.zeros(f, dtype=np.int64)
    converged = np.zeros(f, dtype=bool)
    j_prev = np.full(f, np.inf)
    last_step_um = np.full(f, np.inf)
    r_max = r_max_mm(profile)
    overlap = 1.0 if config.method == "icp" else config.overlap
    active = np.flatnonzero(frames.counts >= 3)
    for _ in range(config.max_iterations + 1):
        if active.size == 0:
            break
        sub = frames.subset(active)
        cur = apply_pose(sub.xy, roll[active], t[active])
        q = np.zeros_like(cur)
        nrm = np.zeros_like(cur)
        cl = profile.closest_reference(cur[sub.mask])
        q[sub.mask], nrm[sub.mask] = cl.point, cl.normal
        d2 = np.where(sub.mask, np.sum((cur - q) ** 2, axis=-1), np.inf)
        k = np.maximum(np.floor(overlap * sub.counts).astype(np.int64), 3)
        k = np.minimum(k, sub.counts)
        if overlap < 1.0:
            thresh = np.take_along_axis(np.sort(d2, axis=1), (k - 1)[:, None], axis=1)
            keep = sub.mask & (d2 <= thresh)
        else:
            keep = sub.mask
        kw = keep.astype(float)
        j = np.sqrt(np.where(keep, d2, 0.0).sum(1) / kw.sum(1)) * 1000.0
        done = ((j_prev[active] - j) < config.tol_um) & (last_step_um[active] <= config.effective_step_tol_um)
        rms[active] = j
        converged[active[done]] = True
        if iters[active].max(initial=0) >= config.max_iterations:
            break
        go = ~done
        if not go.any():
            break
        if config.method == "p2l":
            theta, dt = _gauss_newton_p2l(cur[go], q[go], nrm[go], kw[go])
        else:
            theta, dt = _rigid_2d(cur[go], q[go], kw[go])
        ids = active[go]
        c, s = np.cos(theta), np.sin(theta)
        tx, ty = t[ids, 0], t[ids, 1]
        t[ids] = np.stack([c * tx - s * ty, s * tx + c * ty], axis=1) + dt
        roll[ids] = roll[ids] + theta
        last_step_um[ids] = 1000.0 * (np.hypot(dt[:, 0], dt[:, 1]) + np.abs(theta) * r_max)
        iters[ids] += 1
        j_prev[active] = j
        active = ids
    return roll, t, rms, iters, converged
