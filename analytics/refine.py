"""Wear-aware refinement of the fine pose: a robust point-to-line fit in which each rail's wear is a
free shape that vanishes at the rail's edges.

Why. The rails are the only surfaces whose normals point along y (the insulators are vertical), so
only they fix the offset ``ty``. Rail wear moves the rail surfaces outward, the upper rail up and
the lower one down; a fit to the *design* profile sees a worn bore as an offset whenever the two
rails wear differently (their rates differ, the occluded sector hides part of one rail). Trimming
(``overlap``) drops the most worn pairs but at 1,500-3,000 shots more than a quarter of the points are
worn and the kept ones pull: measured pose p99 7.9-15.5 um at 1,500 shots, 12.9-53.9 um at 3,000,
from a run-wide ``ty`` bias of up to 45 um.

What is observable. A y shift moves every rail point by about the same amount along its normal
(``cos`` of at most 25 degrees over the arc: 0.91-1.0); wear that is uniform across a rail is
therefore indistinguishable from a shift, to within that 9 %. What separates them is where the
wear is known: the rail edges at the junctions with the insulators, where the arc meets an unworn
surface (the simulator's rail wear falls as ``cos^2`` across the rail and the ablation bands as
``1 - u^2``, both zero at the edges). So each rail's deviation is modelled as
``w(u) = (1 - u^2) (a_0 + a_1 u + ... + a_{K-1} u^(K-1))``, u in [-1, 1] across the rail: any
smooth wear that vanishes at the edges, asymmetric across the rail and different on the two
rails. The pose and the 2K wear coefficients are fitted together (Gauss-Newton on the point-to-line
residuals, Tukey biweight weights of scale ``refine_scale_um`` on the *modelled* residual, so
glints, deposits and foreign bodies get no weight while wear is explained, not rejected). What the
method can promise: the pose relative to the rail edges and the insulators, whatever the wear's
shape in between; what it cannot: a bore whose rails are worn right up to the junctions (then y is
as unknown as the wear there).

The wear terms cost precision: separating a constant from ``(1 - u^2) poly(u)`` rests on the edge
points, so on an unworn bore the fit is noisier than without them. So each frame's wear
coefficients are tested (``chi^2 = a' S a / sigma^2``, S the Schur complement of the pose block in
the normal matrix, 2K degrees of freedom); when ``chi^2 < wear_chi2`` the wear is not significant and
the frame is refitted with the pose alone (``wear_terms = 0``, the same robust fit). Measured (300
frames, 3 launchers): pose p99 1.5-1.7 um at 0 shots, 4.4-4.9 at 600, 4.6-6.0 at 1,500, 4.7-5.1
at 2,000, 4.9-5.6 at 3,000.

Procedure per frame, from the fine pose: ``refine_iterations`` outer iterations, each finding the
closest design points at the current pose and then solving the linearised fit three times (the
first with unit weights for the pairs within ``GATE_MM``, the others re-weighted by the biweight of
the previous solve's modelled residuals); the pose moves by the last solve's step. The outer loop
stops early when a step moves no contour point by more than ``refine_step_tol_um``. ``rms_um`` is then
recomputed: the trimmed RMS J of the fine stage at the final pose (eq. 25).

:func:`refine_register` dispatches between the compiled kernel (:mod:`analytics._kernels.refine`) and
the NumPy reference :func:`refine_register_reference`; the tests compare them.
"""
from __future__ import annotations

import numpy as np

from ._kernels import batch_kernel, by_engine
from .fine import r_max_mm
from .frames import PaddedFrames, apply_pose
from .profile import RAIL_REGIONS, BoreProfile
from .registration_types import RegistrationConfig
from .tolerances import MAX_CONDITION

__all__ = ["GATE_MM", "INNER_SOLVES", "WEAR_RIDGE", "rail_segments", "refine_register", "refine_register_compiled",
           "refine_register_reference"]

#: pairs farther than this from the design take no part in a frame's first solve (glints: 0.3-4 mm)
GATE_MM = 1.0
#: added to the wear terms' diagonal of the normal matrix, so that a rail without points (occluded,
#: cut off) leaves its terms at zero instead of making the fit singular
WEAR_RIDGE = 1e-6
#: solves per outer iteration: one with the gate, then re-weighted by the biweight
INNER_SOLVES = 3


def rail_segments(profile: BoreProfile) -> np.ndarray:
    """The rails' segments as the kernel's table (2, 3): segment index, s0_mm, length_mm."""
    rows = []
    for name in RAIL_REGIONS:
        i = profile.rails[name].segment
        sg = profile.segments[i]
        rows.append((float(i), sg.s0_mm, sg.length_mm))
    return np.array(rows, dtype=float)


def refine_register(frames: PaddedFrames, profile: BoreProfile, roll0: np.ndarray, t0: np.ndarray,
                    config: RegistrationConfig = RegistrationConfig()):
    """Wear-aware robust refinement of the poses ``roll0`` (F,), ``t0`` (F, 2) (the fine stage's).

    Returns roll (F,), t (F, 2), rms_um (F,) (trimmed J at the final pose), wear_fitted (F,) bool
    (the frame's wear terms were significant and kept)."""
    run = by_engine(config.engine, refine_register_compiled, refine_register_reference, "registration.engine")
    return run(frames, profile, roll0, t0, config)


def refine_register_compiled(frames: PaddedFrames, profile: BoreProfile, roll0: np.ndarray, t0: np.ndarray,
                             config: RegistrationConfig = RegistrationConfig()):
    """:func:`refine_register` by the compiled kernel (parallel over frames from PARALLEL_MIN_FRAMES)."""
    kernel = batch_kernel("refine", "refine_batch", frames.n_frames)
    return kernel(np.ascontiguousarray(frames.xy), frames.counts.astype(np.int64),
                  np.ascontiguousarray(roll0, dtype=float), np.ascontiguousarray(t0, dtype=float).reshape(-1, 2),
                  profile.segment_table, rail_segments(profile), config.effective_wear_terms,
                  float(config.refine_scale_um), float(config.wear_chi2), int(config.refine_iterations),
                  float(config.refine_step_tol_um), r_max_mm(profile),
                  float(1.0 if config.method == "icp" else config.overlap), GATE_MM, INNER_SOLVES, WEAR_RIDGE,
                  MAX_CONDITION)


def _basis(cur, q, nrm, s, seg, mask, rails, k_terms):
    """Residuals r (F, M) mm and the Jacobian (F, M, 3 + 2K): pose columns, then K per rail."""
    r = np.where(mask, np.sum((cur - q) * nrm, axis=-1), 0.0)
    cols = [cur[..., 0] * nrm[..., 1] - cur[..., 1] * nrm[..., 0], nrm[..., 0], nrm[..., 1]]
    for idx, s0, length in rails:
        on = mask & (seg == int(idx))
        u = np.clip(2.0 * (s - s0) / length - 1.0, -1.0, 1.0)
        for k in range(k_terms):
            cols.append(np.where(on, (1.0 - u * u) * u ** k, 0.0))
    return r, np.stack(cols, axis=-1) * mask[..., None]


def _fit(frames, profile, roll0, t0, k_terms, config):
    """The robust fit with ``k_terms`` wear terms per rail; returns roll, t, chi2 (F,) of the wear terms."""
    f = frames.n_frames
    roll, t = np.array(roll0, dtype=float), np.array(t0, dtype=float).reshape(f, 2)
    chi2 = np.zeros(f)
    rails = rail_segments(profile)
    c_mm = config.refine_scale_um * 1e-3
    r_max = r_max_mm(profile)
    active = np.flatnonzero(frames.counts >= 3)
    for _ in range(config.refine_iterations):
        if active.size == 0:
            break
        sub = frames.subset(active)
        m = sub.mask
        cur = apply_pose(sub.xy, roll[active], t[active])
        q, nrm = np.zeros_like(cur), np.zeros_like(cur)
        s, seg = np.zeros(m.shape), np.full(m.shape, -1)
        cl = profile.closest_reference(cur[m])
        q[m], nrm[m], s[m], seg[m] = cl.point, cl.normal, cl.s_mm, cl.segment
        r, jac = _basis(cur, q, nrm, s, seg, m, rails, k_terms)
        w = (m & (np.abs(r) < GATE_MM)).astype(float)
        ok = np.ones(active.size, dtype=bool)
        for _ in range(INNER_SOLVES):
            jw = jac * w[..., None]
            h = np.einsum("fmi,fmj->fij", jw, jac)
            h[:, np.arange(3, h.shape[-1]), np.arange(3, h.shape[-1])] += WEAR_RIDGE
            g = np.einsum("fmi,fm->fi", jw, r)
            ok &= np.linalg.cond(h) < MAX_CONDITION
            h[~ok] = np.eye(h.shape[-1])
            x = np.linalg.solve(h, -g[..., None])[..., 0]
            x[~ok] = 0.0
            res = r + np.einsum("fmi,fi->fm", jac, x)
            z = res / c_mm
            w = np.where(m & (np.abs(z) < 1.0), (1.0 - z * z) ** 2, 0.0)
        if k_terms:
            a = x[:, 3:]
            schur = h[:, 3:, 3:] - h[:, 3:, :3] @ np.linalg.solve(h[:, :3, :3], h[:, :3, 3:])
            sig2 = (w * res * res).sum(1) / np.maximum(w.sum(1), 1e-300)
            chi2[active] = np.where(ok, np.einsum("fi,fij,fj->f", a, schur, a) / np.maximum(sig2, 1e-300), 0.0)
        theta, dt = x[:, 0], x[:, 1:3]
        c, sn = np.cos(theta), np.sin(theta)
        tx, ty = t[active, 0], t[active, 1]
        t[active] = np.stack([c * tx - sn * ty, sn * tx + c * ty], axis=1) + dt
        roll[active] += theta
        moved_um = 1000.0 * (np.hypot(dt[:, 0], dt[:, 1]) + np.abs(theta) * r_max)
        active = active[ok & (moved_um > config.refine_step_tol_um)]
    return roll, t, chi2


def _trimmed_rms_um(frames, profile, roll, t, overlap):
    """The fine stage's trimmed RMS J (eq. 25) at the poses given (F,), NaN for frames of < 3 points."""
    cur = apply_pose(frames.xy, roll, t)
    q = np.zeros_like(cur)
    m = frames.mask
    q[m] = profile.closest_reference(cur[m]).point
    d2 = np.where(m, np.sum((cur - q) ** 2, axis=-1), np.inf)
    k = np.minimum(np.maximum(np.floor(overlap * frames.counts).astype(np.int64), 3), frames.counts)
    thresh = np.take_along_axis(np.sort(d2, axis=1), np.maximum(k - 1, 0)[:, None], axis=1)
    keep = m & (d2 <= thresh)
    rms = np.sqrt(np.where(keep, d2, 0.0).sum(1) / np.maximum(keep.sum(1), 1)) * 1000.0
    return np.where(frames.counts >= 3, rms, np.nan)


def refine_register_reference(frames: PaddedFrames, profile: BoreProfile, roll0: np.ndarray, t0: np.ndarray,
                              config: RegistrationConfig = RegistrationConfig()):
    """NumPy reference of :func:`refine_register`: batched over frames."""
    f = frames.n_frames
    k_terms = config.effective_wear_terms
    roll, t, chi2 = _fit(frames, profile, roll0, t0, k_terms, config)
    wear = (chi2 >= config.wear_chi2) if k_terms else np.zeros(f, dtype=bool)
    plain = np.flatnonzero(~wear & (frames.counts >= 3))
    if k_terms and plain.size:
        r2, t2, _ = _fit(frames.subset(plain), profile, np.asarray(roll0, float)[plain],
                         np.asarray(t0, float).reshape(f, 2)[plain], 0, config)
        roll[plain], t[plain] = r2, t2
    overlap = 1.0 if config.method == "icp" else config.overlap
    return roll, t, _trimmed_rms_um(frames, profile, roll, t, overlap), wear
