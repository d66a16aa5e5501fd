"""Coarse registration (the method's section 3, eq. 16-21): a pose from circle and parabola fits
of the two rails.

For each rail, the points within ``|xi| <= arc_window_mm`` of the design rail apex (xi measured along
the rail tangent) and within a band of the design arc are fitted with a least-squares circle (Kasa
form, eq. 16-17: ``x^2 + y^2 + D x + E y + F = 0``, centre ``(-D/2, -E/2)``). The roll is the angle
between the line joining the two design arc centres and the line joining the fitted centres
(eq. 18). The points, rotated by that roll, are then fitted in each rail's local frame with a
least-squares parabola ``eta = a xi^2 + b xi + c`` (eq. 19-20); its vertex ``(-b/2a, c - b^2/4a)``
is compared with the vertex of the same fit to the design arc, and the mean over the two rails is
the offset (eq. 21). Two passes: the second re-centres the windows with the first pass's pose and
narrows the band. ``RegistrationConfig.coarse`` also selects the RANSAC rows of the method's
Table 2 (compiled engine only).

:func:`coarse_register` dispatches on ``config.engine`` between :func:`coarse_register_compiled`
(kernels of :mod:`analytics._kernels.coarse`) and the NumPy reference
:func:`coarse_register_reference`: same signature, same :class:`CoarseResult`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._kernels import batch_kernel, by_engine
from ._kernels.layout import rail_row
from .errors import DegenerateFitError
from .frames import PaddedFrames, apply_pose, rotate
from .profile import RAIL_REGIONS, BoreProfile, RailGeometry
from .registration_types import COARSE_METHODS, CoarseResult, RegistrationConfig
from .tolerances import MAX_CONDITION, MIN_CENTRE_SEPARATION_MM, MIN_FIT_POINTS, MIN_PARABOLA_CURVATURE_PER_MM

__all__ = ["fit_circles", "fit_parabolas", "RailModel", "rail_models", "rail_table", "coarse_register",
           "coarse_register_compiled", "coarse_register_reference", "CoarseResult"]


def _solve_batched(m: np.ndarray, rhs: np.ndarray, n: np.ndarray):
    """Solve F small normal-equation systems m (F, k, k) x = rhs (F, k).

    Returns x (F, k) and ok (F,); systems with fewer than MIN_FIT_POINTS points or a condition number
    above MAX_CONDITION are not solved (ok False, x NaN)."""
    f, k = rhs.shape
    x = np.full((f, k), np.nan)
    ok = n >= MIN_FIT_POINTS
    if ok.any():
        cond = np.full(f, np.inf)
        cond[ok] = np.linalg.cond(m[ok])
        ok &= cond < MAX_CONDITION
    if ok.any():
        x[ok] = np.linalg.solve(m[ok], rhs[ok][..., None])[..., 0]
    return x, ok


def _moments(basis: np.ndarray, target: np.ndarray, w: np.ndarray):
    """Normal equations of a weighted linear LS fit per frame.

    basis (F, M, k), target (F, M), w (F, M) 0/1 -> M (F, k, k), rhs (F, k), n (F,)."""
    bw = basis * w[..., None]
    m = np.einsum("fmi,fmj->fij", bw, basis)
    rhs = np.einsum("fmi,fm->fi", bw, target)
    return m, rhs, w.sum(axis=1)


def fit_circles(xy: np.ndarray, w: np.ndarray, origin: np.ndarray):
    """Least-squares (Kasa) circle per frame, eq. 16-17.

    xy (F, M, 2) mm, w (F, M) 0/1 weights, origin (2,) a point near the centre (conditioning).
    Minimises ``sum w (u^2 + v^2 + D u + E v + F)^2`` with (u, v) = xy - origin.
    Returns centre (F, 2) mm, radius (F,) mm, ok (F,) bool.
    """
    uv = xy - origin
    u, v = uv[..., 0], uv[..., 1]
    basis = np.stack([u, v, np.ones_like(u)], axis=-1)
    m, rhs, n = _moments(basis, -(u * u + v * v), w)
    sol, ok = _solve_batched(m, rhs, n)
    centre = origin - 0.5 * sol[:, :2]
    r2 = 0.25 * (sol[:, 0] ** 2 + sol[:, 1] ** 2) - sol[:, 2]
    ok &= r2 > 0
    return centre, np.sqrt(np.where(ok, r2, np.nan)), ok


def fit_parabolas(xi: np.ndarray, eta: np.ndarray, w: np.ndarray):
    """Least-squares parabola ``eta = a xi^2 + b xi + c`` per frame and its vertex, eq. 19-20.

    xi, eta, w: (F, M). Returns vertex_xi (F,), vertex_eta (F,), ok (F,). When the curvature |a| is
    below MIN_PARABOLA_CURVATURE_PER_MM the vertex is not observable along xi: ``vertex_xi`` is 0 and
    ``vertex_eta`` is c.
    """
    basis = np.stack([xi * xi, xi, np.ones_like(xi)], axis=-1)
    m, rhs, n = _moments(basis, eta, w)
    sol, ok = _solve_batched(m, rhs, n)
    a, b, c = sol[:, 0], sol[:, 1], sol[:, 2]
    curved = np.abs(a) >= MIN_PARABOLA_CURVATURE_PER_MM
    safe_a = np.where(curved, a, 1.0)
    vxi = np.where(curved, -b / (2 * safe_a), 0.0)
    veta = np.where(curved, c - b * b / (4 * safe_a), c)
    return vxi, veta, ok


@dataclass(frozen=True)
class RailModel:
    """A rail as the coarse fits see it: its geometry, the window half-width along the apex tangent
    and the vertex (xi, eta) of the LS parabola fitted to the design arc in that window (eq. 19-21)."""

    rail: RailGeometry
    window_mm: float
    design_vertex: tuple[float, float]  # (xi, eta) of the LS parabola fitted to the design arc


def rail_models(profile: BoreProfile, cfg: RegistrationConfig) -> tuple[RailModel, ...]:
    """The rails' windows and design vertices (cached on the profile per window setting)."""
    key = ("rail_models", cfg.arc_window_mm)
    if key not in profile.cache:
        profile.cache[key] = _build_rail_models(profile, cfg)
    return profile.cache[key]


def _build_rail_models(profile: BoreProfile, cfg: RegistrationConfig) -> tuple[RailModel, ...]:
    models = []
    for name in RAIL_REGIONS:
        rail = profile.rails[name]
        window = min(cfg.arc_window_mm, 0.8 * rail.half_chord_mm)
        seg = profile.segments[rail.segment]
        # design arc sampled uniformly along the chord within the window
        s_mid = seg.s0_mm + 0.5 * seg.length_mm
        s = s_mid + np.linspace(-1, 1, 2001) * 0.5 * seg.length_mm
        pts, _ = profile.point_at(s)
        xi, eta = _local(pts[None], rail)
        w = (np.abs(xi) <= window).astype(float)
        vxi, veta, ok = fit_parabolas(xi, eta, w)
        if not ok[0]:
            raise DegenerateFitError(f"cannot fit a parabola to the design arc of '{name}' within "
                                     f"|xi| <= {window:.3g} mm", field="registration.arc_window_mm")
        models.append(RailModel(rail, float(window), (float(vxi[0]), float(veta[0]))))
    return tuple(models)


def _local(xy: np.ndarray, rail: RailGeometry):
    """Rail-local coordinates (xi along the apex tangent, eta along the outward normal)."""
    d = xy - np.asarray(rail.apex)
    return d @ np.asarray(rail.tangent), d @ np.asarray(rail.normal)


def _window(xy_bore: np.ndarray, mask: np.ndarray, model: RailModel, band_mm: float) -> np.ndarray:
    rail = model.rail
    xi, _ = _local(xy_bore, rail)
    rho = np.linalg.norm(xy_bore - np.asarray(rail.centre), axis=-1) - rail.radius_mm
    return mask & (np.abs(xi) <= model.window_mm) & (np.abs(rho) <= band_mm)


def _coarse_pass(frames: PaddedFrames, models, roll0, t0, band_mm):
    f = frames.n_frames
    cur = apply_pose(frames.xy, roll0, t0)
    windows = [_window(cur, frames.mask, m, band_mm).astype(float) for m in models]
    status = np.full(f, "ok", dtype=object)
    centres, ok = [], np.ones(f, dtype=bool)
    for m, w in zip(models, windows):
        c, _, good = fit_circles(frames.xy, w, np.asarray(m.rail.centre) - t0.mean(axis=0))
        centres.append(c)
        status[~good & ok] = f"circle fit of {m.rail.region} degenerate ({int(np.median(w.sum(1)))} points in window)"
        ok &= good
    cu, cl = (np.asarray(m.rail.centre) for m in models)
    if np.hypot(*(cu - cl)) >= MIN_CENTRE_SEPARATION_MM:
        dm = centres[0] - centres[1]
        roll = np.arctan2(cu[1] - cl[1], cu[0] - cl[0]) - np.arctan2(dm[:, 1], dm[:, 0])
        roll = np.mod(roll + np.pi, 2 * np.pi) - np.pi
    else:  # coincident design centres: the roll is not observable from them (eq. 18)
        roll = np.array(roll0, dtype=float)
    roll = np.where(ok, roll, roll0)
    rot = rotate(frames.xy, roll)
    t_sum = np.zeros((f, 2))
    for m, w in zip(models, windows):
        xi, eta = _local(rot, m.rail)
        vxi, veta, good = fit_parabolas(xi, eta, w)
        status[~good & ok] = f"parabola fit of {m.rail.region} degenerate"
        ok &= good
        tan, nrm = np.asarray(m.rail.tangent), np.asarray(m.rail.normal)
        dxi = m.design_vertex[0] - vxi
        deta = m.design_vertex[1] - veta
        t_sum += dxi[:, None] * tan + deta[:, None] * nrm
    t = np.where(ok[:, None], t_sum / len(models), t0)
    return roll, t, ok, status


def rail_table(profile: BoreProfile, config: RegistrationConfig) -> np.ndarray:
    """The rails as the coarse kernels' table (2, RAIL_WIDTH; columns in :mod:`analytics._kernels.layout`),
    cached on the profile per window setting."""
    key = ("rail_table", config.arc_window_mm)
    if key not in profile.cache:
        rows = []
        for m in rail_models(profile, config):
            r = m.rail
            rows.append(rail_row(r.centre, r.radius_mm, r.apex, r.tangent, r.normal, m.window_mm, m.design_vertex))
        profile.cache[key] = np.array(rows, dtype=float)
    return profile.cache[key]


def coarse_register(frames: PaddedFrames, profile: BoreProfile,
                    config: RegistrationConfig = RegistrationConfig(),
                    rng: np.random.Generator | None = None) -> CoarseResult:
    """Coarse pose of every frame from circle (roll, eq. 16-18) and parabola (offset, eq. 19-21) fits
    of the two rails (``config.coarse`` picks LS or RANSAC fits). Frames whose fits are degenerate keep
    the identity pose, ``ok`` False. ``rng`` seeds RANSAC (default: a fixed seed, so runs repeat)."""
    run = by_engine(config.engine, coarse_register_compiled, coarse_register_reference, "registration.engine")
    return run(frames, profile, config, rng)


def coarse_register_compiled(frames: PaddedFrames, profile: BoreProfile,
                             config: RegistrationConfig = RegistrationConfig(),
                             rng: np.random.Generator | None = None) -> CoarseResult:
    """:func:`coarse_register` by the compiled kernel (parallel over frames from PARALLEL_MIN_FRAMES)."""
    seed = int(rng.integers(1, 2**31 - 2)) if rng is not None else 12345
    kernel = batch_kernel("coarse", "coarse_batch", frames.n_frames)
    roll, t, ok = kernel(np.ascontiguousarray(frames.xy), frames.counts.astype(np.int64), rail_table(profile, config),
                         COARSE_METHODS[config.coarse], float(config.coarse_band_mm), float(config.refine_band_mm),
                         seed, int(config.ransac_iterations), float(config.ransac_threshold_mm))
    status = np.where(ok, "ok", "coarse fits degenerate").astype(object)
    return CoarseResult(roll, t[:, 0], t[:, 1], ok, status)


def coarse_register_reference(frames: PaddedFrames, profile: BoreProfile,
                              config: RegistrationConfig = RegistrationConfig(),
                              rng: np.random.Generator | None = None) -> CoarseResult:
    """NumPy reference of :func:`coarse_register`: LS circles and parabolas, two passes (``coarse``
    ``"ls"``; ``rng`` is unused, there is no RANSAC here)."""
    models = rail_models(profile, config)
    f = frames.n_frames
    roll, t = np.zeros(f), np.zeros((f, 2))
    roll1, t1, ok1, status = _coarse_pass(frames, models, roll, t, config.coarse_band_mm)
    roll2, t2, ok2, status2 = _coarse_pass(frames, models, roll1, t1, config.refine_band_mm)
    use2 = ok1 & ok2
    roll = np.where(use2, roll2, np.where(ok1, roll1, 0.0))
    t = np.where(use2[:, None], t2, np.where(ok1[:, None], t1, 0.0))
    status = np.where(ok1, np.where(ok2, "ok", status2), status)
    return CoarseResult(roll, t[:, 0], t[:, 1], ok1, status)
