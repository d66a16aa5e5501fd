"""Whole-run refinement of the poses on the deviation grid (``registration.refine = "grid"``).

Why. The per-frame refinements (:mod:`analytics.refine`) fit each frame alone and assume that the
rail edges next to the insulators are unworn. On a bore whose rails are worn across their whole
width (current crowding, an old bore), whose rails wear unequally (armature lean) or whose insulators
are eroded at the junctions (aluminium splash, the method's Fig. 9), a trimmed fit of one frame
drops one rail's worn points or the other's and its vertical offset flips between the two (84-250 um
frame to frame, issue 18). This stage uses what the data *can* tell:

* **What a profile determines.** A rigid motion of the laser plane moves the two rails (and the two
  insulators) in *opposite* directions along their outward normals; wear moves each surface
  outward. So any wear that is the same on both rails (or on both insulators) is separable from the
  pose; only the *difference* between the rails' edge levels is not (an offset ``ty`` against the
  split of wear between the rails), and neither, on the insulators, is the difference of their mean
  levels against ``tx``.
* **What the data cannot separate, stated.** The fit's gauge is "the rail edges of the two rails are
  worn equally" (one common edge level ``c``); on a bore whose edges are clean this is exact, on one
  worn to the edges the true offset lies within ``|c|`` of the estimate (wear is outward: with edge
  levels ``e_u, e_l >= 0`` the error ``(e_u - e_l) / 2`` is at most ``(e_u + e_l) / 2 = c``). That bound
  is returned as ``ty_split_bound_um`` and is part of ``ty_u95_um``; it is never hidden.
* **What changes slowly.** Wear changes slowly along z; the trolley jitters from frame to frame. So
  the wear is estimated per frame (pass 1); the part of it that a frame determines worst, the
  *difference* between the two rails' shapes, is smoothed along the run by a running median over
  ``grid_smooth_frames`` frames and held, and each frame's pose is refitted with everything the two
  rails and the insulators share left free per frame (pass 2): the frame-to-frame part of the pose
  then rests on all the frame's cells, not on a few edge cells, and a frame cannot jump to a mode
  its neighbours rule out.

Model (per frame f, per cell j of a rail or insulator, deviation ``d_fj`` um at the fine pose,
design point ``(x_j, y_j)`` mm, outward normal ``(nx_j, ny_j)``)::

    d_fj = - (r_j dθ_f + nx_j dtx_f + ny_j dty_f)                         pose (mrad, um)
           + [rail]  c_f + b_f ξ_j + (1 - u_j^2) Σ_k a_{f,rail,k} P_k(u_j)   wear, k < K
           + [insul] Σ_l e_{f,l} P_l(η_j)                                  both insulators, l < L
           + noise                                                         (eq. G1)

``r_j = x_j ny_j - y_j nx_j`` (mm: 1 mrad moves the point r_j um along its normal), ``u`` in [-1, 1]
across the rail arc, ``ξ = x / half chord`` (a lean of the rails: one term for both, or one per rail
with ``rail_tilt = "per_rail"``, which leaves the roll to the insulators), ``η = y / half height``
along both insulators (one shape for both), ``P_k`` Legendre polynomials. Solved for all frames at
once (normal matrices from one product per group of cells) by iteratively re-weighted least squares:
least squares over the cells within ``GRID_GATE_UM`` of their surface's median level in the frame
(a fine pose that took one rail's wear for an offset leaves that whole rail off: it is kept), then
``GRID_IRLS`` re-weightings by Tukey's
biweight of ``grid_tukey_k`` times the frame's robust residual scale (1.4826 x MAD, at least
``grid_min_scale_um``), so that deposits, gouges and foreign bodies get no weight while wear is
explained, not rejected. Pass 2 (eq. G2): ``d_fj - Σ_k t̃_{f,k} (U_k - L_k)_j`` against the pose and
the shared terms, ``t = (a_up - a_low) / 2`` the rails' shape difference, ``t̃`` its running median. A
frame whose pass 2 drops more than ``grid_hold_drop_cells`` cells beyond pass 1 (its wear changed
within the window: a band's edge, a gouge) keeps its pass-1 pose. A frame with fewer than
``rail_terms + MIN_RAIL_CELLS_EXTRA`` cells on either rail is not refined (no gauge): it keeps its
fine pose and states no uncertainty.

Eq. G2b, where K terms misfit. Only the rails' shape *difference* reaches ty, and K terms misfit a
narrow, unequal wear peak (a contact band half the rail's width, worn 480 / 270 um). Pass 1b (the
model-order pass below: pass 1's weights, ``difference_terms`` rail terms, one solve) follows it
better, and where it does, pass 1's ty moves with the order the same way over many frames. So a run
holds pass 1b's difference instead of pass 1's when the running median of that move (ty of pass 1b
minus ty of pass 1) has a median magnitude over the run above ``DIFFERENCE_Z`` standard errors
(1.2533 sigma / sqrt(n_w), sigma its robust scatter about the running median). Elsewhere the move is
noise, and holding more terms would only add it: on sparse profiles (600 points a frame) it doubled
the ty error.

Uncertainty (eq. G3, per frame, 95 %): ``u95(q) = 1.96 sqrt(var_2(q) + 1.2533^2 v_1(q) / n_w) + b(q)``
for q in (roll, tx, ty): ``var_2`` the pose variance of pass 2 (``s^2 (A' W A)^-1``, s the weighted
residual RMS), ``v_1`` the larger of pass 1's and of the scatter of pass 1 about pass 2 over the run
(1.4826 MAD: the cells' errors are correlated, so the covariance alone understates pass 1's noise),
``n_w`` the window (for a frame that kept its pass-1 pose, ``v_1`` alone); ``b`` the systematic
bound: for ty ``|c| / min ny + |ty_K - ty_{K+2}|`` (the split bound: an edge level c can hide an offset up to c over the smallest rail normal's y component; plus
the model-order term, the change of the estimate when the wear model gets two more terms), for tx
and roll the model-order term alone. The systematic terms are smoothed like the wear (running
median) and added linearly, not in quadrature, because they are correlated along the run.

Before this stage, :func:`analytics.bore_registration.repair_mode_jumps` re-registers the frames whose
fine pose jumps off their neighbours' (a profile turned upside down on a symmetric design). The
defaults were chosen on the tuning split of :mod:`sensors.family` (docs/accuracy.md, "How the default
was chosen").
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .deviation import DeviationGrid
from .profile import RAIL_REGIONS, BoreProfile
from .running import MAD_TO_SIGMA, masked_median, robust_sd, running_median
from .uncertainty import pose_sensitivity

__all__ = ["DIFFERENCE_Z", "GRID_GATE_UM", "RAIL_TILTS", "GridDesign", "GridRefinement", "grid_design", "grid_refine", "masked_median",
           "running_median"]

#: cells farther than this from their surface's median level in the frame (a rail arc, an insulator
#: segment) take no part in its first (least-squares) solve: foreign bodies, deep gouges
GRID_GATE_UM = 300.0
#: Tukey re-weightings of pass 1 after its first (least-squares) solve, and of pass 2
GRID_IRLS = 3
#: 1.96: the 95 % coverage factor of a normal error
K95 = 1.959963984540054
#: a frame is refined when each rail keeps at least ``rail_terms`` + this many cells in pass 1
MIN_RAIL_CELLS_EXTRA = 6
#: eq. G2b: a run holds the rails' difference with ``difference_terms`` terms where pass 1's offset
#: moves, when the model gets more terms, by more than this many standard errors over the run
DIFFERENCE_Z = 3.0
#: how the rails' lean (a wear term linear across the rail, not zero at its edges) is modelled
RAIL_TILTS = ("common", "per_rail")


@dataclass(frozen=True)
class GridDesign:
    """The model of eq. G1 over the grid's contour bins: ``cells`` (C,) bin indices used, ``pose``
    (C, 3) columns (mrad, um, um), ``wear`` (C, W) columns, ``n_rail_terms`` K, ``is_rail`` (C,)."""

    cells: np.ndarray
    pose: np.ndarray
    wear: np.ndarray
    n_rail_terms: int
    is_rail: np.ndarray
    rail_pairs: tuple = ()


@dataclass(frozen=True)
class GridRefinement:
    """Pose corrections and their uncertainty for F frames (all (F,)).

    ``d_roll_rad``, ``d_tx_mm``, ``d_ty_mm``: the rigid motion to apply to the registered points
    (``p' = R(d_roll) p + d_t``); ``roll_u95_rad``, ``tx_u95_um``, ``ty_u95_um``: 95 % uncertainty of
    the refined pose (eq. G3); ``ty_split_bound_um``: the systematic part of ``ty_u95_um`` (what the
    data cannot separate from uneven rail wear); ``edge_wear_um``: the common rail-edge level ``c``
    (smoothed); ``held``: the frame kept its pass-1 pose; ``scale_um``: the robust residual scale;
    ``n_cells``: cells with weight in the final fit; ``fitted``: the frame had enough cells."""

    d_roll_rad: np.ndarray
    d_tx_mm: np.ndarray
    d_ty_mm: np.ndarray
    roll_u95_rad: np.ndarray
    tx_u95_um: np.ndarray
    ty_u95_um: np.ndarray
    ty_split_bound_um: np.ndarray
    edge_wear_um: np.ndarray
    held: np.ndarray
    scale_um: np.ndarray
    n_cells: np.ndarray
    fitted: np.ndarray


def _legendre(x: np.ndarray, n: int) -> np.ndarray:
    """P_0..P_{n-1} at x (N,) -> (N, n)."""
    out = np.ones((x.size, max(n, 1)))
    if n > 1:
        out[:, 1] = x
    for k in range(2, n):
        out[:, k] = ((2 * k - 1) * x * out[:, k - 1] - (k - 1) * out[:, k - 2]) / k
    return out[:, :n]


def grid_design(grid_bins, profile: BoreProfile, rail_terms: int, insulator_terms: int,
                rail_tilt: str = "common") -> GridDesign:
    """The columns of eq. G1 for the bins of the rails' arcs and of the insulators."""
    bins = grid_bins
    names = np.asarray(bins.regions, dtype=object)[bins.region]
    rail_seg = {r: profile.rails[r].segment for r in RAIL_REGIONS}
    on_rail = np.zeros(bins.n_bins, dtype=bool)
    for r in RAIL_REGIONS:
        on_rail |= bins.segment == rail_seg[r]
    on_ins = np.array(["insulator" in str(n) for n in names]) & ~on_rail
    cells = np.flatnonzero(on_rail | on_ins)
    p = bins.point_mm[cells]
    # eq. G1's pose columns: um per mrad (r x n / 1000 of analytics.uncertainty's um per rad), tx, ty
    pose = pose_sensitivity(p, bins.normal[cells])[:, [2, 0, 1]] * np.array([1e-3, 1.0, 1.0])
    is_rail = on_rail[cells]
    half_chord = max(profile.rails[r].half_chord_mm for r in RAIL_REGIONS)
    ins_y = p[~is_rail, 1]
    half_h = max(float(np.max(np.abs(ins_y))) if ins_y.size else 1.0, 1e-6)
    cols = [is_rail.astype(float)]
    pairs = {r: [] for r in RAIL_REGIONS}
    for r in RAIL_REGIONS:
        i = rail_seg[r]
        sg = profile.segments[i]
        on = bins.segment[cells] == i
        if rail_tilt == "per_rail":
            pairs[r].append(len(cols))
            cols.append(np.where(on, p[:, 0] / half_chord, 0.0))
        elif r == RAIL_REGIONS[0]:
            cols.append(np.where(is_rail, p[:, 0] / half_chord, 0.0))
        u = np.clip(2.0 * (bins.centres_mm[cells] - sg.s0_mm) / sg.length_mm - 1.0, -1.0, 1.0)
        leg = _legendre(u, rail_terms) * (1.0 - u * u)[:, None]
        pairs[r].extend(range(len(cols), len(cols) + rail_terms))
        cols.extend(np.where(on, leg[:, k], 0.0) for k in range(rail_terms))
    eta = np.clip(p[:, 1] / half_h, -1.0, 1.0)
    leg = _legendre(eta, insulator_terms)
    cols.extend(np.where(~is_rail, leg[:, k], 0.0) for k in range(insulator_terms))
    rail_pairs = tuple(np.asarray(pairs[r], dtype=np.int64) for r in RAIL_REGIONS)
    return GridDesign(cells, pose, np.stack(cols, axis=1), rail_terms, is_rail, rail_pairs)


def _irls(d: np.ndarray, m: np.ndarray, a: np.ndarray, k_tukey: float, min_scale_um: float,
          w0: np.ndarray | None = None, scale0: np.ndarray | None = None, n_iter: int = GRID_IRLS,
          surface: np.ndarray | None = None, pose_cov: bool = True):
    """Robust fit ``d ~ a x`` per frame: d (F, C) um (0 where not m), m (F, C) bool, a (C, P).

    The normal matrices of all frames are one product, ``w @ (a_c a_c')`` (F, C) x (C, P*P). Returns
    x (F, P), weights (F, C), scale (F,), the pose's diagonal of the inverse normal matrices (F, 3) (None
    with ``pose_cov=False``), the weighted residual variance s^2 (F,) and ok (F,) (enough cells to fit)."""
    f, c = d.shape
    p = a.shape[1]
    # cells grouped by which columns they touch (a rail cell: the pose and its rail's terms; an
    # insulator cell: the pose and the insulator terms): each group's normal matrix is small
    pattern = a != 0
    groups = []
    for key in np.unique(pattern, axis=0):
        rows = np.flatnonzero((pattern == key).all(1))
        cols = np.flatnonzero(key)
        sub = a[np.ix_(rows, cols)]
        groups.append((rows, cols, (sub[:, :, None] * sub[:, None, :]).reshape(rows.size, cols.size ** 2)))
    if w0 is None:
        # the first solve's gate is about each surface's own level in the frame, not about the
        # design: a fine pose that took one rail's wear for an offset leaves that rail's cells
        # hundreds of um off, all together (they are kept); a body or a glint is off its neighbours
        near = np.zeros_like(m)
        for g in np.unique(surface):
            on = surface == g
            level = masked_median(d[:, on], m[:, on])
            near[:, on] = np.abs(d[:, on] - np.nan_to_num(level)[:, None]) < GRID_GATE_UM
        w = (m & near).astype(float)
        scale = None
    else:
        w = w0.copy()
        scale = scale0
    ridge = 1e-6 * np.eye(p)
    for it in range(n_iter + 1):
        h = np.zeros((f, p, p))
        for rows, cols, outer in groups:
            h[:, cols[:, None], cols[None, :]] += (w[:, rows] @ outer).reshape(f, cols.size, cols.size)
        h += ridge
        g = (w * d) @ a
        ok = (w > 0).sum(1) > p + 2
        h[~ok] = np.eye(p)
        last = it == n_iter
        rhs = g[..., None]
        if last and pose_cov:
            # the pose's diagonal of the inverse normal matrix, (F, 3): three more right-hand sides of
            # the same factorisation, not the whole inverse (P = 19-29 columns)
            rhs = np.concatenate([rhs, np.broadcast_to(np.eye(p)[:, :3], (f, p, 3))], axis=2)
        sol = np.linalg.solve(h, rhs)
        x = sol[..., 0]
        x[~ok] = 0.0
        res = d - x @ a.T
        if last:
            break
        if scale is None or it > 0:
            mad = masked_median(np.abs(res), m & (w > 0))
            scale = np.maximum(np.nan_to_num(MAD_TO_SIGMA * mad, nan=min_scale_um), min_scale_um)
        z = res / (k_tukey * scale[:, None])
        w = np.where(m & (np.abs(z) < 1.0), (1.0 - z * z) ** 2, 0.0)
    hinv_pose = sol[:, np.arange(3), 1 + np.arange(3)] if pose_cov else None
    n_eff = (w > 0).sum(1)
    s2 = (w * res * res).sum(1) / np.maximum(w.sum(1) * (n_eff - p) / np.maximum(n_eff, 1), 1e-300)
    return x, w, scale, hinv_pose, s2, ok


def _split_shapes(des: GridDesign, wear_x: np.ndarray):
    """Columns shared by both rails and the insulators ``sym`` (C, S), the columns of the rails' shape
    *difference* ``anti`` (C, K) and its coefficients (F, K) from pass 1's wear ``wear_x`` (F, W):
    with ``a_up = s + t``, ``a_low = s - t`` per pair of rail columns."""
    up, low = des.rail_pairs
    shared = np.setdiff1d(np.arange(des.wear.shape[1]), np.concatenate([up, low]))
    wu, wl = des.wear[:, up], des.wear[:, low]
    sym = np.concatenate([des.wear[:, shared], wu + wl], axis=1)
    anti = wu - wl
    return sym, anti, 0.5 * (wear_x[:, up] - wear_x[:, low])


def grid_refine(grid: DeviationGrid, profile: BoreProfile, **kw) -> GridRefinement:
    """Refine the poses of a run from its deviation grid at the fine poses (eq. G1-G3); see
    :func:`grid_refine_unlimited` for the arguments. The matrix products run on one BLAS thread
    (``threadpoolctl``): they are small (a few hundred cells by 20 terms per frame), so threads only
    cost, and a product's bits must not depend on how many threads the machine has."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return grid_refine_unlimited(grid, profile, **kw)


def grid_refine_unlimited(grid: DeviationGrid, profile: BoreProfile, *, rail_terms: int = 5, insulator_terms: int = 4,
                smooth_frames: int = 11, tukey_k: float = 4.685, min_scale_um: float = 2.0,
                hold_drop_cells: int = 16, rail_tilt: str = "common", difference_terms: int = 7,
                order: np.ndarray | None = None) -> GridRefinement:
    """Refine the poses of a run from its deviation grid at the fine poses (eq. G1-G3).

    ``grid`` is the run's grid (F frames) before events are flagged; only its ``trusted`` cells of the
    rails' arcs and the insulators are used. ``order`` (F,) puts the frames in axial order (default:
    frame order). Returns the corrections and uncertainties of :class:`GridRefinement`."""
    f = grid.n_frames
    if rail_tilt not in RAIL_TILTS:
        raise ValueError(f"rail_tilt must be one of {RAIL_TILTS}, got {rail_tilt!r}")
    des = grid_design(grid.bins, profile, rail_terms, insulator_terms, rail_tilt)
    col = np.full(grid.bins.n_bins, -1)
    col[des.cells] = np.arange(des.cells.size)
    keep = grid.trusted & (col[grid.bin] >= 0) & np.isfinite(grid.deviation_um)
    d = np.zeros((f, des.cells.size))
    m = np.zeros((f, des.cells.size), dtype=bool)
    d[grid.frame_pos[keep], col[grid.bin[keep]]] = grid.deviation_um[keep]
    m[grid.frame_pos[keep], col[grid.bin[keep]]] = True

    a1 = np.concatenate([-des.pose, des.wear], axis=1)
    x1, w1, sc1, hi1, s21, ok1 = _irls(d, m, a1, tukey_k, min_scale_um, surface=grid.bins.segment[des.cells])
    # the gauge needs both rails: a frame with too few cells on either (cut off, occluded) is not
    # refined (it keeps its fine pose, its uncertainty is not stated)
    both = np.ones(f, dtype=bool)
    for seg in (profile.rails[r].segment for r in RAIL_REGIONS):
        on = grid.bins.segment[des.cells] == seg
        both &= ((w1 > 0) & on[None, :]).sum(1) >= rail_terms + MIN_RAIL_CELLS_EXTRA
    ok1 &= both
    # pass 1b, one solve with pass 1's weights and more terms: ``difference_terms`` per rail (or, when
    # that is not above K, K + 2) and two more on the insulators. The change of its pose from pass 1's
    # is the model-order term of eq. G3; with ``difference_terms`` > K it also gives the difference
    # between the rails' shapes for the frames where K terms misfit (eq. G2b, below)
    fine_rails = difference_terms > rail_terms
    des2 = grid_design(grid.bins, profile, difference_terms if fine_rails else rail_terms + 2, insulator_terms + 2,
                       rail_tilt)
    a2 = np.concatenate([-des2.pose, des2.wear], axis=1)
    x2, _, _, hi2, s22, _ = _irls(d, m, a2, tukey_k, min_scale_um, w0=w1, scale0=sc1, n_iter=0, pose_cov=fine_rails)
    var1 = s21[:, None] * hi1

    # pass 2: the difference between the rails' shapes held at its running median; the pose with
    # everything the two rails (and insulators) share free per frame
    sym, anti, a_anti = _split_shapes(des, x1[:, 3:])
    def held_shape(coef, cols):
        """The rails' difference held at its running median (a frame's own where no window has one), (F, C)."""
        med = running_median(coef, smooth_frames, order, ok1)
        return np.where(np.isfinite(med), med, coef) @ cols.T

    held_cells = held_shape(a_anti, anti)
    fine = np.zeros(f, dtype=bool)
    if fine_rails:
        # eq. G2b: where K terms misfit the rails, the offset of pass 1 moves when the model gets
        # more terms, the same way over many frames (a narrow, unequal wear peak: 7-11 um at 1,500-
        # 3,000 shots); where they do not, it moves only by noise, which on sparse profiles is
        # large and which the more-terms difference would add to every pose. So a run holds the
        # difference of pass 1b where the running median of that move of ty is significant over
        # the run, its median magnitude more than DIFFERENCE_Z standard errors (1.2533 sigma /
        # sqrt(n_w), sigma the run's robust scatter of the move about its running median), and
        # pass 1's otherwise. Per run, not per frame: a frame's window passes the test by chance
        # often enough on sparse profiles, and there the more-terms difference is at its worst
        move = np.where(ok1, x2[:, 2] - x1[:, 2], np.nan)
        sys_move = running_median(move, smooth_frames, order, ok1)
        have = ok1 & np.isfinite(sys_move)
        if have.sum() >= 5:
            se = 1.2533 * robust_sd(move[have] - sys_move[have]) / np.sqrt(max(smooth_frames, 1))
            fine = ok1 if float(np.median(np.abs(sys_move[have]))) > DIFFERENCE_Z * se else fine
        if fine.any():
            _, anti_d, a_anti_d = _split_shapes(des2, x2[:, 3:])
            held_cells = np.where(fine[:, None], held_shape(a_anti_d, anti_d), held_cells)
    d2 = np.where(m, d - held_cells, 0.0)
    x3, w3, sc3, hi3, s23, ok3 = _irls(d2, m, np.concatenate([-des.pose, sym], axis=1), tukey_k, min_scale_um,
                                       w0=w1, scale0=sc1, n_iter=GRID_IRLS - 1)
    x3 = x3[:, :3]
    var2 = s23[:, None] * hi3
    n1, n3 = (w1 > 0).sum(1), (w3 > 0).sum(1)
    held = ok1 & (~ok3 | (n1 - n3 > hold_drop_cells))
    pose = np.where(held[:, None], x1[:, :3], x3)
    # what the held wear carries of pass 1's noise: the fit's own variance, or, when larger, the
    # scatter of pass 1 about pass 2 measured over the run (cells' errors are correlated, the
    # covariance alone understates it); a median of n_w frames keeps 1.2533^2 / n_w of it
    # (the difference's own pass: pass 1, or pass 1b on the frames of eq. G2b); a frame that keeps
    # its pass-1 pose carries pass 1's noise whole
    def scatter(x):
        diff = (x[:, :3] - x3)[ok1 & ok3]
        return robust_sd(diff) ** 2 if diff.shape[0] >= 5 else np.zeros(3)

    v1 = np.maximum(var1, scatter(x1)[None, :])
    vd = np.where(fine[:, None], np.maximum(s22[:, None] * hi2, scatter(x2)[None, :]), v1) if fine.any() else v1
    var = np.where(held[:, None], v1, var2 + vd * (1.2533 ** 2 / max(smooth_frames, 1)))

    order_term = running_median(np.abs(x2[:, :3] - x1[:, :3]), smooth_frames, order, ok1)
    order_term = np.nan_to_num(order_term, nan=0.0)
    edge = np.nan_to_num(running_median(x1[:, 3], smooth_frames, order, ok1), nan=0.0)
    # a shift dty moves a rail cell by ny dty along its normal, ny >= cos of the arc's half angle:
    # the edge level c explains an offset of up to |c| / min ny
    ny_min = max(float(np.min(np.abs(des.pose[des.is_rail, 2]))), 0.5) if des.is_rail.any() else 1.0
    split = np.abs(edge) / ny_min + order_term[:, 2]
    u95 = K95 * np.sqrt(np.maximum(var, 0.0))
    ok3 &= both
    fitted = both & (ok1 | ok3)
    pose[~fitted] = 0.0
    return GridRefinement(
        d_roll_rad=pose[:, 0] * 1e-3, d_tx_mm=pose[:, 1] * 1e-3, d_ty_mm=pose[:, 2] * 1e-3,
        roll_u95_rad=(u95[:, 0] + order_term[:, 0]) * 1e-3, tx_u95_um=u95[:, 1] + order_term[:, 1],
        ty_u95_um=u95[:, 2] + split, ty_split_bound_um=split, edge_wear_um=edge, held=held,
        scale_um=np.where(held, sc1, sc3), n_cells=np.where(held, n1, n3), fitted=fitted)

