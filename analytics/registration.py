"""Registration of measured profiles to the design profile (the method's section 3).

A pose maps the laser-plane frame to the bore frame, ``p_bore = R(roll) @ p_plane + t``.

* **Coarse** (:func:`coarse_register`). For each rail, the points within ``|xi| <= arc_window_mm`` of
  the design rail apex (xi measured along the rail tangent) and within a band of the design arc are
  fitted with a least-squares circle (Kasa form, eq. 16-17:
  ``x^2 + y^2 + D x + E y + F = 0``, centre ``(-D/2, -E/2)``). The roll is the angle between the line
  joining the two design arc centres and the line joining the fitted centres (eq. 18). The points,
  rotated by that roll, are then fitted in each rail's local frame with a least-squares parabola
  ``eta = a xi^2 + b xi + c`` (eq. 19-20); its vertex ``(-b/2a, c - b^2/4a)`` is compared with the
  vertex of the same fit to the design arc, and the mean over the two rails is the offset (eq. 21).
  Two passes: the second re-centres the windows with the first pass's pose and narrows the band.
* **Fine** (:func:`fine_register`): trimmed ICP. Each iteration pairs every point with its closest
  design-contour point (analytic, on lines and arcs), keeps the ``overlap`` fraction with the smallest
  distances (default 0.75: pairs beyond the third quartile are trimmed, found by selection, not a
  sort), evaluates the trimmed RMS ``J = sqrt(sum_kept d_i^2 / N_kept)`` (eq. 25), stops when
  ``J_prev - J < tol_um`` (default 0.1 um, the method's threshold), and otherwise moves the frame:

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

Everything is batched over frames: padded (F, M, 2) arrays, no loop over points; frames are
processed in chunks of ``chunk_frames`` so memory is bounded by a chunk, not by the run.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .errors import ConfigError, DegenerateFitError
from .frames import PaddedFrames, apply_pose, pad_frames, rotate
from .profile import RAIL_REGIONS, BoreProfile, RailGeometry
from .tolerances import (MAX_CONDITION, MIN_CENTRE_SEPARATION_MM, MIN_FIT_POINTS,
                         MIN_PARABOLA_CURVATURE_PER_MM)

#: Below this many frames the kernels run on the calling thread (waking the thread pool costs more).
PARALLEL_MIN_FRAMES = 64
STATUS_OK = "ok"
STATUS_NOT_CONVERGED = "not_converged"


METHODS = ("p2l", "tricp", "icp")
COARSE_METHODS = {"none": 0, "ls-circle": 1, "ransac-circle": 2, "ransac-circle+ls-parabola": 3,
                  "ransac-circle+ransac-parabola": 4, "ls": 5}


@dataclass(frozen=True)
class RegistrationConfig:
    """Registration settings; defaults are the method's, except the fine-stage solver.

    ``method`` (fine stage, all trimmed at ``overlap`` except ``icp``):

    * ``"p2l"`` (default): trimmed point-to-line ICP, Gauss-Newton on the residuals along the design
      normal, ``r_i = (R p_i + t - q_i) . n_i``. Same trimming and stopping rule as TrICP; it converges
      in 2-4 iterations instead of 20-30, at equal or better accuracy (``bore bench registration``).
    * ``"tricp"``: the method's trimmed point-to-point ICP (eq. 22-28).
    * ``"icp"``: plain point-to-point ICP, nothing trimmed (for comparison).

    ``coarse``: ``"ls"`` (LS circle roll + LS parabola offset, the method's choice), ``"none"`` (start
    from the identity pose), or the other rows of the method's Table 2: ``"ls-circle"`` (roll and
    offset from LS circles), ``"ransac-circle"``, ``"ransac-circle+ls-parabola"``,
    ``"ransac-circle+ransac-parabola"`` (compiled engine only; RANSAC draws from the ``rng`` passed to
    :func:`register_frames`).
    """

    method: str = "p2l"
    coarse: str = "ls"
    arc_window_mm: float = 20.0
    coarse_band_mm: float = 5.0
    refine_band_mm: float = 1.0
    overlap: float = 0.75
    tol_um: float = 0.1
    step_rule: str = "auto"
    step_tol_um: float = 0.1
    max_iterations: int = 100
    chunk_frames: int = 1024
    engine: str = "numba"
    ransac_iterations: int = 100
    ransac_threshold_mm: float = 0.05

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"expected one of {', '.join(METHODS)}, got {self.method!r}", field="registration.method")
        if self.coarse not in COARSE_METHODS:
            raise ConfigError(f"expected one of {', '.join(COARSE_METHODS)}, got {self.coarse!r}",
                              field="registration.coarse")
        if self.step_rule not in ("auto", "on", "off"):
            raise ConfigError(f"expected 'auto', 'on' or 'off', got {self.step_rule!r}", field="registration.step_rule")
        if self.engine == "numpy" and self.coarse not in ("ls", "none"):
            raise ConfigError("the numpy reference implements coarse 'ls' and 'none' only", field="registration.coarse")
        if not 0.1 <= self.overlap <= 1.0:
            raise ConfigError(f"expected 0.1 <= overlap <= 1, got {self.overlap}", field="registration.overlap")
        for name in ("arc_window_mm", "coarse_band_mm", "refine_band_mm", "tol_um", "step_tol_um",
                     "ransac_threshold_mm"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"expected a positive value, got {getattr(self, name)}",
                                  field=f"registration.{name}")
        if self.engine not in ("numba", "numpy"):
            raise ConfigError(f"expected 'numba' or 'numpy', got {self.engine!r}", field="registration.engine")
        if self.max_iterations < 1 or self.chunk_frames < 1:
            raise ConfigError("expected max_iterations >= 1 and chunk_frames >= 1", field="registration")

    @property
    def effective_step_tol_um(self) -> float:
        """The step rule's threshold in force (inf when the rule is off)."""
        on = self.step_rule == "on" or (self.step_rule == "auto" and self.method != "p2l")
        return self.step_tol_um if on else float("inf")

    def as_dict(self) -> dict:
        d = asdict(self)
        d["step_rule_effective"] = "on" if np.isfinite(self.effective_step_tol_um) else "off"
        return d


@dataclass(frozen=True)
class CoarseResult:
    """Coarse poses of F frames: ``roll_rad``, ``tx_mm``, ``ty_mm`` (F,), ``ok`` (F,) bool and a
    ``status`` string per frame (``"ok"`` or why the fit was degenerate)."""

    roll_rad: np.ndarray
    tx_mm: np.ndarray
    ty_mm: np.ndarray
    ok: np.ndarray
    status: np.ndarray


@dataclass(frozen=True)
class RegistrationResult:
    """Per-frame registration of F frames (all arrays shape (F,)).

    ``roll_rad``, ``tx_mm``, ``ty_mm``: final pose; ``rms_um``: trimmed RMS residual J at the final
    pose; ``iterations``: fine iterations applied; ``converged``: J stopped decreasing by ``tol_um``
    within ``max_iterations``; ``coarse_*``: the coarse pose the fine stage started from;
    ``coarse_ok``: the coarse fits were well-conditioned (else the fine stage started from the
    identity pose); ``status``: ``"ok"``, ``"not_converged"`` or the reason the frame could not be registered
    (its pose is then NaN).
    """

    roll_rad: np.ndarray
    tx_mm: np.ndarray
    ty_mm: np.ndarray
    rms_um: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    coarse_roll_rad: np.ndarray
    coarse_tx_mm: np.ndarray
    coarse_ty_mm: np.ndarray
    coarse_ok: np.ndarray
    status: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.roll_rad.size)

    @property
    def t_mm(self) -> np.ndarray:
        """Offsets as (F, 2)."""
        return np.stack([self.tx_mm, self.ty_mm], axis=1)

    @property
    def registered(self) -> np.ndarray:
        """Frames with a finite pose (F,) bool."""
        return np.isfinite(self.roll_rad)


# ---------------------------------------------------------------------------- batched least squares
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


# ---------------------------------------------------------------------------- coarse registration
@dataclass(frozen=True)
class _RailModel:
    rail: RailGeometry
    window_mm: float
    design_vertex: tuple[float, float]  # (xi, eta) of the LS parabola fitted to the design arc


def _rail_models(profile: BoreProfile, cfg: RegistrationConfig) -> tuple[_RailModel, ...]:
    """The rails' windows and design vertices (cached on the profile per window setting)."""
    key = ("rail_models", cfg.arc_window_mm)
    if key not in profile.cache:
        profile.cache[key] = _build_rail_models(profile, cfg)
    return profile.cache[key]


def _build_rail_models(profile: BoreProfile, cfg: RegistrationConfig) -> tuple[_RailModel, ...]:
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
        models.append(_RailModel(rail, float(window), (float(vxi[0]), float(veta[0]))))
    return tuple(models)


def _local(xy: np.ndarray, rail: RailGeometry):
    """Rail-local coordinates (xi along the apex tangent, eta along the outward normal)."""
    d = xy - np.asarray(rail.apex)
    return d @ np.asarray(rail.tangent), d @ np.asarray(rail.normal)


def _window(xy_bore: np.ndarray, mask: np.ndarray, model: _RailModel, band_mm: float) -> np.ndarray:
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


def _rail_table(models) -> np.ndarray:
    """The rails as the compiled kernels' table (layout in :mod:`analytics._regkernels`)."""
    rows = []
    for m in models:
        r = m.rail
        rows.append([*r.centre, r.radius_mm, *r.apex, *r.tangent, *r.normal, m.window_mm, *m.design_vertex])
    return np.array(rows, dtype=float)


def coarse_register(frames: PaddedFrames, profile: BoreProfile,
                    config: RegistrationConfig = RegistrationConfig(),
                    rng: np.random.Generator | None = None) -> CoarseResult:
    """Coarse pose of every frame from circle (roll, eq. 16-18) and parabola (offset, eq. 19-21) fits
    of the two rails (``config.coarse`` picks LS or RANSAC fits). Frames whose fits are degenerate keep
    the identity pose, ``ok`` False. ``rng`` seeds RANSAC (default: a fixed seed, so runs repeat)."""
    models = _rail_models(profile, config)
    if config.engine == "numba":
        from ._regkernels import coarse_batch, coarse_batch_serial

        seed = int(rng.integers(1, 2**31 - 2)) if rng is not None else 12345
        if ("rail_table", config.arc_window_mm) not in profile.cache:
            profile.cache[("rail_table", config.arc_window_mm)] = _rail_table(models)
        kernel = coarse_batch if frames.n_frames >= PARALLEL_MIN_FRAMES else coarse_batch_serial
        roll, t, ok = kernel(np.ascontiguousarray(frames.xy), frames.counts.astype(np.int64),
                                   profile.cache[("rail_table", config.arc_window_mm)], COARSE_METHODS[config.coarse], float(config.coarse_band_mm),
                                   float(config.refine_band_mm), seed, int(config.ransac_iterations),
                                   float(config.ransac_threshold_mm))
        status = np.where(ok, "ok", "coarse fits degenerate").astype(object)
        return CoarseResult(roll, t[:, 0], t[:, 1], ok, status)
    return coarse_register_reference(frames, models, config)


def coarse_register_reference(frames: PaddedFrames, models, config: RegistrationConfig) -> CoarseResult:
    """NumPy reference of the LS coarse registration (two passes)."""
    f = frames.n_frames
    roll, t = np.zeros(f), np.zeros((f, 2))
    roll1, t1, ok1, status = _coarse_pass(frames, models, roll, t, config.coarse_band_mm)
    roll2, t2, ok2, status2 = _coarse_pass(frames, models, roll1, t1, config.refine_band_mm)
    use2 = ok1 & ok2
    roll = np.where(use2, roll2, np.where(ok1, roll1, 0.0))
    t = np.where(use2[:, None], t2, np.where(ok1[:, None], t1, 0.0))
    status = np.where(ok1, np.where(ok2, "ok", status2), status)
    return CoarseResult(roll, t[:, 0], t[:, 1], ok1, status)


# ---------------------------------------------------------------------------- fine registration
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


def _r_max(profile: BoreProfile) -> float:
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
    if config.engine == "numpy":
        return fine_register_reference(frames, profile, roll0, t0, config)
    from ._regkernels import FINE_P2L, FINE_P2P, fine_batch, fine_batch_serial

    overlap = 1.0 if config.method == "icp" else config.overlap
    mode = FINE_P2L if config.method == "p2l" else FINE_P2P
    kernel = fine_batch if frames.n_frames >= PARALLEL_MIN_FRAMES else fine_batch_serial
    roll, t, rms, iters, conv = kernel(
        np.ascontiguousarray(frames.xy), frames.counts.astype(np.int64), np.asarray(roll0, float),
        np.ascontiguousarray(t0, dtype=float).reshape(-1, 2), profile._table, mode, float(overlap),
        float(config.tol_um), float(config.effective_step_tol_um), int(config.max_iterations), _r_max(profile))
    return roll, t, rms, iters, conv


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
    r_max = _r_max(profile)
    overlap = 1.0 if config.method == "icp" else config.overlap
    active = np.flatnonzero(frames.counts >= 3)
    for _ in range(config.max_iterations + 1):
        if active.size == 0:
            break
        sub = frames.subset(active)
        cur = apply_pose(sub.xy, roll[active], t[active])
        q = np.zeros_like(cur)
        nrm = np.zeros_like(cur)
        cl = profile.closest(cur[sub.mask])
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


def register_frames(frames: PaddedFrames, profile: BoreProfile,
                    config: RegistrationConfig = RegistrationConfig(),
                    rng: np.random.Generator | None = None) -> RegistrationResult:
    """Coarse then fine registration of every frame, in chunks of ``config.chunk_frames``.

    ``rng`` is used only by the RANSAC coarse variants."""
    f = frames.n_frames
    out = {k: np.full(f, np.nan) for k in ("roll", "tx", "ty", "rms", "croll", "ctx", "cty")}
    iters = np.zeros(f, dtype=np.int64)
    conv = np.zeros(f, dtype=bool)
    status = np.full(f, STATUS_OK, dtype=object)
    coarse_ok = np.zeros(f, dtype=bool)
    for start in range(0, f, config.chunk_frames):
        rows = np.arange(start, min(f, start + config.chunk_frames))
        sub = frames.subset(rows)
        if config.coarse != "none":
            co = coarse_register(sub, profile, config, rng)
            roll0, t0 = co.roll_rad, np.stack([co.tx_mm, co.ty_mm], axis=1)
            coarse_ok[rows] = co.ok
        else:
            roll0, t0 = np.zeros(rows.size), np.zeros((rows.size, 2))
        roll, t, rms, it, cv = fine_register(sub, profile, roll0, t0, config)
        out["roll"][rows], out["tx"][rows], out["ty"][rows] = roll, t[:, 0], t[:, 1]
        out["croll"][rows], out["ctx"][rows], out["cty"][rows] = roll0, t0[:, 0], t0[:, 1]
        out["rms"][rows] = rms
        iters[rows], conv[rows] = it, cv
    too_few = frames.counts < 3
    for k in ("roll", "tx", "ty", "rms"):
        out[k][too_few] = np.nan
    status[too_few] = "fewer than 3 points"
    status[~too_few & ~conv] = STATUS_NOT_CONVERGED
    return RegistrationResult(out["roll"], out["tx"], out["ty"], out["rms"], iters, conv,
                              out["croll"], out["ctx"], out["cty"], coarse_ok, status)


def register_points(frame_index: np.ndarray, xy: np.ndarray, n_frames: int, profile: BoreProfile,
                    config: RegistrationConfig = RegistrationConfig()) -> RegistrationResult:
    """Register long-format points: ``frame_index`` (N,) positions in [0, n_frames), ``xy`` (N, 2) mm."""
    return register_frames(pad_frames(frame_index, xy, n_frames), profile, config)


def register_frame(xy: np.ndarray, profile: BoreProfile,
                   config: RegistrationConfig = RegistrationConfig()) -> RegistrationResult:
    """Register a single profile ``xy`` (M, 2) mm; raises DegenerateFitError if it cannot be."""
    pts = np.asarray(xy, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"xy must have shape (M, 2), got {pts.shape}")
    res = register_points(np.zeros(len(pts), dtype=np.int64), pts, 1, profile, config)
    if not res.registered[0]:
        raise DegenerateFitError(f"frame cannot be registered: {res.status[0]}")
    return res


@dataclass(frozen=True)
class FramePose:
    """The registration of one frame, as :func:`register_stream` yields it."""

    key: object
    roll_rad: float
    tx_mm: float
    ty_mm: float
    rms_um: float
    iterations: int
    converged: bool
    status: str


def register_stream(frames, profile: BoreProfile, config: RegistrationConfig = RegistrationConfig(),
                    chunk_frames: int = 32):
    """Live registration: register frames as they arrive.

    ``frames`` is any iterable of ``(key, xy)`` with ``xy`` (M, 2) laser-plane mm (the key is passed
    through: a frame number, a timestamp). Frames are batched ``chunk_frames`` at a time (the last,
    partial chunk when the iterable ends), so memory is bounded by a chunk, not by the run, and one
    :class:`FramePose` is yielded per frame, in order, as soon as its chunk is registered. A
    trolley capturing at 6 frames/s and ``chunk_frames=1`` gets each pose back within one kernel call.
    """
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
    keys: list = []
    pts: list[np.ndarray] = []

    def flush():
        counts = np.array([p.shape[0] for p in pts])
        idx = np.repeat(np.arange(len(pts)), counts)
        res = register_points(idx, np.concatenate(pts) if pts else np.zeros((0, 2)), len(pts), profile, config)
        for i, key in enumerate(keys):
            yield FramePose(key, float(res.roll_rad[i]), float(res.tx_mm[i]), float(res.ty_mm[i]),
                            float(res.rms_um[i]), int(res.iterations[i]), bool(res.converged[i]), str(res.status[i]))
        keys.clear()
        pts.clear()

    for key, xy in frames:
        p = np.asarray(xy, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"frame {key!r}: xy must have shape (M, 2), got {p.shape}")
        keys.append(key)
        pts.append(p[np.isfinite(p).all(axis=1)])
        if len(keys) >= chunk_frames:
            yield from flush()
    if keys:
        yield from flush()
