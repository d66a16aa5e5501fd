"""Coarse registration kernels: LS (Kasa) and RANSAC circles (eq. 16-18), LS and RANSAC parabolas
(eq. 19-21), the two-pass coarse pose of a frame and its batch over frames.

They implement the NumPy reference :func:`analytics.coarse.coarse_register_reference` (LS circle
and LS parabola, the method's choice; the tests compare them) and the benchmark-only variants of the
method's Table 2 (RANSAC circles and parabolas, circle-only offsets; modes in :mod:`.layout`).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..tolerances import MIN_CENTRE_SEPARATION_MM, MIN_FIT_POINTS, MIN_PARABOLA_CURVATURE_PER_MM
from .jit import parallel_and_serial
from .layout import (APEX_X, APEX_Y, COARSE_NONE, LS_CIRCLE, LS_CIRCLE_LS_PARABOLA, NORMAL_X, NORMAL_Y,
                     RAIL_CX, RAIL_CY, RAIL_R, RANSAC_CIRCLE, RANSAC_CIRCLE_RANSAC_PARABOLA, TANGENT_X,
                     TANGENT_Y, VERTEX_ETA, VERTEX_XI, WINDOW)
from .linalg import solve3

__all__ = ["coarse_batch", "coarse_batch_serial", "circle_ls", "circle_ransac", "parabola_ls",
           "parabola_ransac"]


@nb.njit(cache=True, nogil=True)
def _rand(state):
    """Park-Miller minimal standard generator; state is a 1-element int64 array. Returns [0, 1)."""
    state[0] = (state[0] * 48271) % 2147483647
    return (state[0] - 1) / 2147483646.0


@nb.njit(cache=True, nogil=True)
def circle_ls(px, py, idx, m, ox, oy, use):
    """Kasa LS circle over points idx[:m] where use[j] (eq. 16-17). Returns cx, cy, r, ok."""
    mat = np.zeros((3, 3))
    rhs = np.zeros(3)
    cnt = 0
    for j in range(m):
        if not use[j]:
            continue
        i = idx[j]
        u, v = px[i] - ox, py[i] - oy
        t = -(u * u + v * v)
        bu = (u, v, 1.0)
        for a in range(3):
            rhs[a] += bu[a] * t
            for b in range(3):
                mat[a, b] += bu[a] * bu[b]
        cnt += 1
    if cnt < MIN_FIT_POINTS:
        return 0.0, 0.0, 0.0, False
    sol, ok = solve3(mat, rhs)
    if not ok:
        return 0.0, 0.0, 0.0, False
    r2 = 0.25 * (sol[0] ** 2 + sol[1] ** 2) - sol[2]
    if r2 <= 0:
        return 0.0, 0.0, 0.0, False
    return ox - 0.5 * sol[0], oy - 0.5 * sol[1], math.sqrt(r2), True


@nb.njit(cache=True, nogil=True)
def circle_ransac(px, py, idx, m, ox, oy, state, iters, thr):
    """RANSAC circle (3-point circumcircles, inliers within thr of the circle), LS refit on inliers."""
    use = np.ones(m, dtype=np.bool_)
    if m < MIN_FIT_POINTS:
        return 0.0, 0.0, 0.0, False
    best_n = -1
    bcx = bcy = br = 0.0
    for _ in range(iters):
        a = idx[int(_rand(state) * m)]
        b = idx[int(_rand(state) * m)]
        c = idx[int(_rand(state) * m)]
        ax, ay = px[a] - ox, py[a] - oy
        bx, by = px[b] - ox, py[b] - oy
        cx, cy = px[c] - ox, py[c] - oy
        d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
        if abs(d) < 1e-9:
            continue
        a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
        r = math.sqrt((ax - ux) ** 2 + (ay - uy) ** 2)
        n_in = 0
        for j in range(m):
            i = idx[j]
            if abs(math.sqrt((px[i] - ox - ux) ** 2 + (py[i] - oy - uy) ** 2) - r) < thr:
                n_in += 1
        if n_in > best_n:
            best_n, bcx, bcy, br = n_in, ux, uy, r
    if best_n < MIN_FIT_POINTS:
        return 0.0, 0.0, 0.0, False
    for j in range(m):
        i = idx[j]
        use[j] = abs(math.sqrt((px[i] - ox - bcx) ** 2 + (py[i] - oy - bcy) ** 2) - br) < thr
    return circle_ls(px, py, idx, m, ox, oy, use)


@nb.njit(cache=True, nogil=True)
def _vertex(a, b, c):
    """Vertex (xi, eta) of eta = a xi^2 + b xi + c (eq. 20); (0, c) when |a| is too small to place it."""
    if abs(a) >= MIN_PARABOLA_CURVATURE_PER_MM:
        return -b / (2 * a), c - b * b / (4 * a)
    return 0.0, c


@nb.njit(cache=True, nogil=True)
def parabola_ls(xi, eta, m, use):
    """LS parabola eta = a xi^2 + b xi + c over the first m values where use (eq. 19-20): vertex, ok."""
    mat = np.zeros((3, 3))
    rhs = np.zeros(3)
    cnt = 0
    for j in range(m):
        if not use[j]:
            continue
        x = xi[j]
        bu = (x * x, x, 1.0)
        for a in range(3):
            rhs[a] += bu[a] * eta[j]
            for b in range(3):
                mat[a, b] += bu[a] * bu[b]
        cnt += 1
    if cnt < MIN_FIT_POINTS:
        return 0.0, 0.0, False
    sol, ok = solve3(mat, rhs)
    if not ok:
        return 0.0, 0.0, False
    vx, ve = _vertex(sol[0], sol[1], sol[2])
    return vx, ve, True


@nb.njit(cache=True, nogil=True)
def parabola_ransac(xi, eta, m, state, iters, thr):
    """RANSAC parabola (3-point exact fits, inliers within thr in eta), LS refit on inliers: vertex, ok."""
    use = np.ones(m, dtype=np.bool_)
    if m < MIN_FIT_POINTS:
        return 0.0, 0.0, False
    best_n = -1
    ba = bb = bc = 0.0
    mat = np.empty((3, 3))
    rhs = np.empty(3)
    for _ in range(iters):
        for k in range(3):
            j = int(_rand(state) * m)
            mat[k, 0], mat[k, 1], mat[k, 2] = xi[j] * xi[j], xi[j], 1.0
            rhs[k] = eta[j]
        sol, ok = solve3(mat, rhs)
        if not ok:
            continue
        n_in = 0
        for j in range(m):
            if abs(eta[j] - (sol[0] * xi[j] * xi[j] + sol[1] * xi[j] + sol[2])) < thr:
                n_in += 1
        if n_in > best_n:
            best_n, ba, bb, bc = n_in, sol[0], sol[1], sol[2]
    if best_n < MIN_FIT_POINTS:
        return 0.0, 0.0, False
    for j in range(m):
        use[j] = abs(eta[j] - (ba * xi[j] * xi[j] + bb * xi[j] + bc)) < thr
    return parabola_ls(xi, eta, m, use)


@nb.njit(cache=True, nogil=True)
def _coarse_pass(px, py, n, rails, roll0, tx0, ty0, band, mode, idx, state, iters, thr):
    """One coarse pass (windows placed with the pose (roll0, t0)). Returns roll, tx, ty, ok."""
    c0, s0 = math.cos(roll0), math.sin(roll0)
    counts = np.zeros(2, dtype=np.int64)
    for k in range(2):
        rl = rails[k]
        m = 0
        for i in range(n):
            x = c0 * px[i] - s0 * py[i] + tx0
            y = s0 * px[i] + c0 * py[i] + ty0
            xi = (x - rl[APEX_X]) * rl[TANGENT_X] + (y - rl[APEX_Y]) * rl[TANGENT_Y]
            rho = math.sqrt((x - rl[RAIL_CX]) ** 2 + (y - rl[RAIL_CY]) ** 2) - rl[RAIL_R]
            if abs(xi) <= rl[WINDOW] and abs(rho) <= band:
                idx[k, m] = i
                m += 1
        counts[k] = m
    centres = np.zeros((2, 2))
    for k in range(2):
        m = counts[k]
        ox, oy = rails[k, RAIL_CX] - tx0, rails[k, RAIL_CY] - ty0
        if mode == LS_CIRCLE or mode == LS_CIRCLE_LS_PARABOLA:
            cx, cy, r, ok = circle_ls(px, py, idx[k], m, ox, oy, np.ones(m, dtype=np.bool_))
        else:
            cx, cy, r, ok = circle_ransac(px, py, idx[k], m, ox, oy, state, iters, thr)
        if not ok:
            return roll0, tx0, ty0, False
        centres[k, 0], centres[k, 1] = cx, cy
    dux, duy = rails[0, RAIL_CX] - rails[1, RAIL_CX], rails[0, RAIL_CY] - rails[1, RAIL_CY]
    if math.sqrt(dux * dux + duy * duy) >= MIN_CENTRE_SEPARATION_MM:  # eq. 18
        roll = math.atan2(duy, dux) - math.atan2(centres[0, 1] - centres[1, 1], centres[0, 0] - centres[1, 0])
        roll = (roll + math.pi) % (2 * math.pi) - math.pi
    else:
        roll = roll0
    c, s = math.cos(roll), math.sin(roll)
    tx = ty = 0.0
    for k in range(2):
        rl = rails[k]
        if mode == LS_CIRCLE or mode == RANSAC_CIRCLE:  # offset from the circle centres too
            tx += rl[RAIL_CX] - (c * centres[k, 0] - s * centres[k, 1])
            ty += rl[RAIL_CY] - (s * centres[k, 0] + c * centres[k, 1])
            continue
        m = counts[k]
        xi = np.empty(m)
        eta = np.empty(m)
        for j in range(m):
            i = idx[k, j]
            x = c * px[i] - s * py[i] - rl[APEX_X]
            y = s * px[i] + c * py[i] - rl[APEX_Y]
            xi[j] = x * rl[TANGENT_X] + y * rl[TANGENT_Y]
            eta[j] = x * rl[NORMAL_X] + y * rl[NORMAL_Y]
        if mode == RANSAC_CIRCLE_RANSAC_PARABOLA:
            vxi, veta, ok = parabola_ransac(xi, eta, m, state, iters, thr)
        else:
            vxi, veta, ok = parabola_ls(xi, eta, m, np.ones(m, dtype=np.bool_))
        if not ok:
            return roll0, tx0, ty0, False
        dxi, deta = rl[VERTEX_XI] - vxi, rl[VERTEX_ETA] - veta  # eq. 21
        tx += dxi * rl[TANGENT_X] + deta * rl[NORMAL_X]
        ty += dxi * rl[TANGENT_Y] + deta * rl[NORMAL_Y]
    return roll, 0.5 * tx, 0.5 * ty, True


@nb.njit(cache=True, nogil=True)
def _coarse_frame(px, py, n, rails, mode, band1, band2, seed, iters, thr):
    """Coarse pose of one frame: two passes (identity windows with band1, then the first pass's pose
    with band2). Returns roll, tx, ty, ok."""
    idx = np.empty((2, n), dtype=np.int64)
    state = np.array([seed % 2147483646 + 1], dtype=np.int64)
    r1, x1, y1, ok1 = _coarse_pass(px, py, n, rails, 0.0, 0.0, 0.0, band1, mode, idx, state, iters, thr)
    if not ok1:
        return 0.0, 0.0, 0.0, False
    r2, x2, y2, ok2 = _coarse_pass(px, py, n, rails, r1, x1, y1, band2, mode, idx, state, iters, thr)
    if ok2:
        return r2, x2, y2, True
    return r1, x1, y1, True


def _coarse_batch(xy, counts, rails, mode, band1, band2, seed, iters, thr):
    """Coarse pose of every frame of padded ``xy`` (F, M, 2) with ``counts`` (F,) points, parallel over
    frames. ``rails`` is the rail table, ``mode`` a coarse mode, ``seed`` seeds RANSAC (frame f draws
    from ``seed + 7919 f``). Returns roll (F,), t (F, 2), ok (F,)."""
    f_count = xy.shape[0]
    roll = np.zeros(f_count)
    t = np.zeros((f_count, 2))
    ok = np.zeros(f_count, dtype=np.bool_)
    if mode == COARSE_NONE:
        return roll, t, ok
    for f in nb.prange(f_count):
        n = counts[f]
        if n >= 3:
            roll[f], t[f, 0], t[f, 1], ok[f] = _coarse_frame(xy[f, :n, 0], xy[f, :n, 1], n, rails, mode, band1,
                                                             band2, seed + 7919 * f, iters, thr)
    return roll, t, ok


coarse_batch, coarse_batch_serial = parallel_and_serial(_coarse_batch)
