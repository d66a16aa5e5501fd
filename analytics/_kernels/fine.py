"""Fine registration kernels: trimmed ICP of one frame (point-to-point, eq. 22-28, or point-to-line
Gauss-Newton) and its batch over frames. They implement the NumPy reference
:func:`analytics.fine.fine_register_reference` (the tests compare them).

Compiled without fast-math, like every kernel (:mod:`.jit`: the same bits whichever process compiled it).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .contour import closest_point
from .jit import parallel_and_serial
from .layout import FINE_P2P
from .linalg import solve3

__all__ = ["fine_batch", "fine_batch_serial", "kth_smallest"]


@nb.njit(cache=True, nogil=True)
def kth_smallest(values, buf, k):
    """k-th smallest (1-based) of ``values`` by in-place quickselect on ``buf`` (same length)."""
    n = values.shape[0]
    for i in range(n):
        buf[i] = values[i]
    lo, hi = 0, n - 1
    target = k - 1
    while hi > lo:
        # median of three pivot
        mid = (lo + hi) // 2
        a, b, c = buf[lo], buf[mid], buf[hi]
        if a > b:
            a, b = b, a
        if b > c:
            b = c
            if a > b:
                b = a
        pivot = b
        i, j = lo, hi
        while i <= j:
            while buf[i] < pivot:
                i += 1
            while buf[j] > pivot:
                j -= 1
            if i <= j:
                buf[i], buf[j] = buf[j], buf[i]
                i += 1
                j -= 1
        if target <= j:
            hi = j
        elif target >= i:
            lo = i
        else:
            return buf[target]
    return buf[target]


@nb.njit(cache=True, nogil=True)
def _fine_frame(px, py, n, table, a, tx, ty, mode, overlap, tol_um, step_tol_um, max_iter, r_max):
    """Trimmed ICP of one frame from (a, tx, ty). Returns roll, tx, ty, rms_um, iterations, converged."""
    cx = np.empty(n)
    cy = np.empty(n)
    qx = np.empty(n)
    qy = np.empty(n)
    nx = np.empty(n)
    ny = np.empty(n)
    d2 = np.empty(n)
    sel = np.empty(n)
    k = max(int(math.floor(overlap * n)), 3)
    k = min(k, n)
    j_prev = np.inf
    last_step = np.inf
    it = 0
    j = np.nan
    conv = False
    mat = np.empty((3, 3))
    rhs = np.empty(3)
    while True:
        c, s = math.cos(a), math.sin(a)
        for i in range(n):
            x = c * px[i] - s * py[i] + tx
            y = s * px[i] + c * py[i] + ty
            q0, q1, n0, n1, dd, _, _, _ = closest_point(x, y, table, False)
            cx[i], cy[i], qx[i], qy[i], nx[i], ny[i], d2[i] = x, y, q0, q1, n0, n1, dd
        thr = kth_smallest(d2, sel, k) if k < n else np.inf
        cnt = 0
        acc = 0.0
        for i in range(n):
            if d2[i] <= thr:
                acc += d2[i]
                cnt += 1
        j = math.sqrt(acc / cnt) * 1000.0  # eq. 25
        if (j_prev - j) < tol_um and last_step <= step_tol_um:
            conv = True
            break
        if it >= max_iter:
            break
        if mode == FINE_P2P:  # closed-form rigid motion of the kept pairs, eq. 26-28
            pmx = pmy = qmx = qmy = 0.0
            for i in range(n):
                if d2[i] <= thr:
                    pmx += cx[i]
                    pmy += cy[i]
                    qmx += qx[i]
                    qmy += qy[i]
            pmx /= cnt
            pmy /= cnt
            qmx /= cnt
            qmy /= cnt
            sxx = sxy = syx = syy = 0.0
            for i in range(n):
                if d2[i] <= thr:
                    ux, uy = cx[i] - pmx, cy[i] - pmy
                    vx, vy = qx[i] - qmx, qy[i] - qmy
                    sxx += ux * vx
                    sxy += ux * vy
                    syx += uy * vx
                    syy += uy * vy
            theta = math.atan2(sxy - syx, sxx + syy)
            ct, st = math.cos(theta), math.sin(theta)
            dtx = qmx - (ct * pmx - st * pmy)
            dty = qmy - (st * pmx + ct * pmy)
        else:  # point-to-line Gauss-Newton on r_i = (p_i - q_i) . n_i
            for u in range(3):
                rhs[u] = 0.0
                for v in range(3):
                    mat[u, v] = 0.0
            for i in range(n):
                if d2[i] <= thr:
                    jr = (cx[i] * ny[i] - cy[i] * nx[i], nx[i], ny[i])
                    r = (cx[i] - qx[i]) * nx[i] + (cy[i] - qy[i]) * ny[i]
                    for u in range(3):
                        rhs[u] -= jr[u] * r
                        for v in range(3):
                            mat[u, v] += jr[u] * jr[v]
            sol, ok = solve3(mat, rhs)
            if not ok:
                break
            theta, dtx, dty = sol[0], sol[1], sol[2]
            ct, st = math.cos(theta), math.sin(theta)
        tx, ty = ct * tx - st * ty + dtx, st * tx + ct * ty + dty
        a += theta
        last_step = 1000.0 * (math.sqrt(dtx * dtx + dty * dty) + abs(theta) * r_max)
        j_prev = j
        it += 1
    return a, tx, ty, j, it, conv


def _fine_batch(xy, counts, roll0, t0, table, mode, overlap, tol_um, step_tol_um, max_iter, r_max):
    """Trimmed ICP of every frame of padded ``xy`` (F, M, 2) from (roll0 (F,), t0 (F, 2)), parallel over
    frames: point-to-point (eq. 22-28) or point-to-line, ``mode`` a fine mode, ``table`` the segment
    table, ``r_max`` the bound on |p| over the contour (mm) for the step rule.

    Returns roll (F,), t (F, 2), rms_um (F,), iterations (F,), converged (F,)."""
    f_count = xy.shape[0]
    roll = np.full(f_count, np.nan)
    t = np.full((f_count, 2), np.nan)
    rms = np.full(f_count, np.nan)
    iters = np.zeros(f_count, dtype=np.int64)
    conv = np.zeros(f_count, dtype=np.bool_)
    for f in nb.prange(f_count):
        n = counts[f]
        if n < 3:
            continue
        a, tx, ty, j, it, cv = _fine_frame(xy[f, :n, 0], xy[f, :n, 1], n, table, roll0[f], t0[f, 0], t0[f, 1],
                                           mode, overlap, tol_um, step_tol_um, max_iter, r_max)
        roll[f], t[f, 0], t[f, 1], rms[f], iters[f], conv[f] = a, tx, ty, j, it, cv
    return roll, t, rms, iters, conv


fine_batch, fine_batch_serial = parallel_and_serial(_fine_batch)
