"""Compiled registration and gridding kernels: one frame per task, parallel over frames.

They implement exactly the algorithms of the NumPy references in :mod:`analytics.registration`
and :mod:`analytics.deviation` (the tests compare them), plus the benchmark-only coarse variants
(RANSAC circles and parabolas, circle-only offsets) of the method's Table 2.

Rail table layout (2 rows: upper, lower; float64):
    0 cx 1 cy 2 r 3 apex_x 4 apex_y 5 tangent_x 6 tangent_y 7 normal_x 8 normal_y 9 window_mm
    10 design vertex xi 11 design vertex eta
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from ._kernels import _closest_one

RAIL_WIDTH = 12
# coarse modes
COARSE_NONE = 0
LS_CIRCLE = 1
RANSAC_CIRCLE = 2
RANSAC_CIRCLE_LS_PARABOLA = 3
RANSAC_CIRCLE_RANSAC_PARABOLA = 4
LS_CIRCLE_LS_PARABOLA = 5
# fine modes
FINE_P2P = 0
FINE_P2L = 1

#: fast-math flags that keep inf/NaN semantics (the stopping rule compares with inf)
FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}
MIN_FIT_POINTS = 8
MIN_CURVATURE = 1e-5  # 1/mm, tolerances.MIN_PARABOLA_CURVATURE_PER_MM
MIN_CENTRE_SEPARATION = 1.0  # mm, tolerances.MIN_CENTRE_SEPARATION_MM


@nb.njit(cache=True, nogil=True, inline="always", fastmath=FASTMATH)
def _closest_fast(px, py, table):
    """Closest contour point without trigonometry: (qx, qy, nx, ny, d2).

    Arc interior test: the unit vector u from the centre lies on the arc iff u . m >= cos(h), with m
    the arc's mid direction and h its half span (valid for any span below 360 degrees)."""
    best = np.inf
    bqx = bqy = bnx = bny = 0.0
    for i in range(table.shape[0]):
        row = table[i]
        vertex = 0
        if row[0] == 0.0:
            ax, ay, dx, dy, length = row[3], row[4], row[5], row[6], row[2]
            t = (px - ax) * dx + (py - ay) * dy
            if t <= 0.0:
                t = 0.0
                vertex = 1
            elif t >= length:
                t = length
                vertex = 2
            qx = ax + t * dx
            qy = ay + t * dy
            nx, ny = dy, -dx
        else:
            cx, cy, r, sgn = row[3], row[4], row[5], row[7]
            vx, vy = px - cx, py - cy
            rho = math.sqrt(vx * vx + vy * vy)
            if rho > 0.0:
                ux, uy = vx / rho, vy / rho
            else:
                ux, uy = row[17], row[18]
            if ux * row[17] + uy * row[18] >= row[19]:
                qx, qy = cx + r * ux, cy + r * uy
                nx, ny = sgn * ux, sgn * uy
            else:
                da = (px - row[9]) ** 2 + (py - row[10]) ** 2
                db = (px - row[11]) ** 2 + (py - row[12]) ** 2
                if da <= db:
                    qx, qy, vertex = row[9], row[10], 1
                else:
                    qx, qy, vertex = row[11], row[12], 2
                nx, ny = 0.0, 0.0
        d2 = (px - qx) ** 2 + (py - qy) ** 2
        if d2 < best:
            best = d2
            if vertex == 1:
                nx, ny = row[13], row[14]
            elif vertex == 2:
                nx, ny = row[15], row[16]
            bqx, bqy, bnx, bny = qx, qy, nx, ny
    return bqx, bqy, bnx, bny, best


@nb.njit(cache=True, nogil=True)
def _kth_smallest(values, buf, k):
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
def _solve3(m, b):
    """Solve a 3x3 system by Gaussian elimination with partial pivoting; ok False if singular."""
    a = np.empty((3, 4))
    scale = 0.0
    for i in range(3):
        for j in range(3):
            a[i, j] = m[i, j]
            scale = max(scale, abs(m[i, j]))
        a[i, 3] = b[i]
    x = np.zeros(3)
    if scale == 0.0:
        return x, False
    for c in range(3):
        p = c
        for r in range(c + 1, 3):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if abs(a[p, c]) <= 1e-13 * scale:
            return x, False
        if p != c:
            for j in range(4):
                a[c, j], a[p, j] = a[p, j], a[c, j]
        for r in range(c + 1, 3):
            f = a[r, c] / a[c, c]
            for j in range(c, 4):
                a[r, j] -= f * a[c, j]
    for c in range(2, -1, -1):
        s = a[c, 3]
        for j in range(c + 1, 3):
            s -= a[c, j] * x[j]
        x[c] = s / a[c, c]
    return x, True


@nb.njit(cache=True, nogil=True)
def _rand(state):
    """Park-Miller minimal standard generator; state is a 1-element int64 array. Returns [0, 1)."""
    state[0] = (state[0] * 48271) % 2147483647
    return (state[0] - 1) / 2147483646.0


@nb.njit(cache=True, nogil=True)
def _circle_ls(px, py, idx, m, ox, oy, use):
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
    sol, ok = _solve3(mat, rhs)
    if not ok:
        return 0.0, 0.0, 0.0, False
    r2 = 0.25 * (sol[0] ** 2 + sol[1] ** 2) - sol[2]
    if r2 <= 0:
        return 0.0, 0.0, 0.0, False
    return ox - 0.5 * sol[0], oy - 0.5 * sol[1], math.sqrt(r2), True


@nb.njit(cache=True, nogil=True)
def _circle_ransac(px, py, idx, m, ox, oy, state, iters, thr):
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
    return _circle_ls(px, py, idx, m, ox, oy, use)


@nb.njit(cache=True, nogil=True)
def _vertex(a, b, c):
    if abs(a) >= MIN_CURVATURE:
        return -b / (2 * a), c - b * b / (4 * a)
    return 0.0, c


@nb.njit(cache=True, nogil=True)
def _parabola_ls(xi, eta, m, use):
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
    sol, ok = _solve3(mat, rhs)
    if not ok:
        return 0.0, 0.0, False
    vx, ve = _vertex(sol[0], sol[1], sol[2])
    return vx, ve, True


@nb.njit(cache=True, nogil=True)
def _parabola_ransac(xi, eta, m, state, iters, thr):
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
        sol, ok = _solve3(mat, rhs)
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
    return _parabola_ls(xi, eta, m, use)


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
            xi = (x - rl[3]) * rl[5] + (y - rl[4]) * rl[6]
            rho = math.sqrt((x - rl[0]) ** 2 + (y - rl[1]) ** 2) - rl[2]
            if abs(xi) <= rl[9] and abs(rho) <= band:
                idx[k, m] = i
                m += 1
        counts[k] = m
    centres = np.zeros((2, 2))
    for k in range(2):
        m = counts[k]
        ox, oy = rails[k, 0] - tx0, rails[k, 1] - ty0
        if mode == LS_CIRCLE or mode == LS_CIRCLE_LS_PARABOLA:
            cx, cy, r, ok = _circle_ls(px, py, idx[k], m, ox, oy, np.ones(m, dtype=np.bool_))
        else:
            cx, cy, r, ok = _circle_ransac(px, py, idx[k], m, ox, oy, state, iters, thr)
        if not ok:
            return roll0, tx0, ty0, False
        centres[k, 0], centres[k, 1] = cx, cy
    dux, duy = rails[0, 0] - rails[1, 0], rails[0, 1] - rails[1, 1]
    if math.sqrt(dux * dux + duy * duy) >= MIN_CENTRE_SEPARATION:
        roll = math.atan2(duy, dux) - math.atan2(centres[0, 1] - centres[1, 1], centres[0, 0] - centres[1, 0])
        roll = (roll + math.pi) % (2 * math.pi) - math.pi
    else:
        roll = roll0
    c, s = math.cos(roll), math.sin(roll)
    tx = ty = 0.0
    for k in range(2):
        rl = rails[k]
        if mode == LS_CIRCLE or mode == RANSAC_CIRCLE:  # offset from the circle centres too
            tx += rl[0] - (c * centres[k, 0] - s * centres[k, 1])
            ty += rl[1] - (s * centres[k, 0] + c * centres[k, 1])
            continue
        m = counts[k]
        xi = np.empty(m)
        eta = np.empty(m)
        for j in range(m):
            i = idx[k, j]
            x = c * px[i] - s * py[i] - rl[3]
            y = s * px[i] + c * py[i] - rl[4]
            xi[j] = x * rl[5] + y * rl[6]
            eta[j] = x * rl[7] + y * rl[8]
        if mode == RANSAC_CIRCLE_RANSAC_PARABOLA:
            vxi, veta, ok = _parabola_ransac(xi, eta, m, state, iters, thr)
        else:
            vxi, veta, ok = _parabola_ls(xi, eta, m, np.ones(m, dtype=np.bool_))
        if not ok:
            return roll0, tx0, ty0, False
        dxi, deta = rl[10] - vxi, rl[11] - veta
        tx += dxi * rl[5] + deta * rl[7]
        ty += dxi * rl[6] + deta * rl[8]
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


@nb.njit(cache=True, parallel=True, nogil=True)
def coarse_batch(xy, counts, rails, mode, band1, band2, seed, iters, thr):
    """Coarse pose of every frame, parallel over frames. Returns roll (F,), t (F, 2), ok (F,)."""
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


@nb.njit(cache=True, nogil=True)
def coarse_batch_serial(xy, counts, rails, mode, band1, band2, seed, iters, thr):
    """:func:`coarse_batch` on the calling thread (for a few frames: no thread-pool wake-up)."""
    f_count = xy.shape[0]
    roll = np.zeros(f_count)
    t = np.zeros((f_count, 2))
    ok = np.zeros(f_count, dtype=np.bool_)
    if mode == COARSE_NONE:
        return roll, t, ok
    for f in range(f_count):
        n = counts[f]
        if n >= 3:
            roll[f], t[f, 0], t[f, 1], ok[f] = _coarse_frame(xy[f, :n, 0], xy[f, :n, 1], n, rails, mode, band1,
                                                             band2, seed + 7919 * f, iters, thr)
    return roll, t, ok


@nb.njit(cache=True, nogil=True, fastmath=FASTMATH)
def _fine_frame(px, py, n, table, a, tx, ty, mode, overlap, tol_um, step_tol_um, max_iter, r_max):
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
            q0, q1, n0, n1, dd = _closest_fast(x, y, table)
            cx[i], cy[i], qx[i], qy[i], nx[i], ny[i], d2[i] = x, y, q0, q1, n0, n1, dd
        thr = _kth_smallest(d2, sel, k) if k < n else np.inf
        cnt = 0
        acc = 0.0
        for i in range(n):
            if d2[i] <= thr:
                acc += d2[i]
                cnt += 1
        j = math.sqrt(acc / cnt) * 1000.0
        if (j_prev - j) < tol_um and last_step <= step_tol_um:
            conv = True
            break
        if it >= max_iter:
            break
        if mode == FINE_P2P:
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
            sol, ok = _solve3(mat, rhs)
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


@nb.njit(cache=True, parallel=True, nogil=True)
def fine_batch(xy, counts, roll0, t0, table, mode, overlap, tol_um, step_tol_um, max_iter, r_max):
    """Trimmed ICP of every frame from (roll0, t0): point-to-point (eq. 22-28) or point-to-line.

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


@nb.njit(cache=True, nogil=True)
def fine_batch_serial(xy, counts, roll0, t0, table, mode, overlap, tol_um, step_tol_um, max_iter, r_max):
    """:func:`fine_batch` on the calling thread (for a few frames: no thread-pool wake-up)."""
    f_count = xy.shape[0]
    roll = np.full(f_count, np.nan)
    t = np.full((f_count, 2), np.nan)
    rms = np.full(f_count, np.nan)
    iters = np.zeros(f_count, dtype=np.int64)
    conv = np.zeros(f_count, dtype=np.bool_)
    for f in range(f_count):
        n = counts[f]
        if n < 3:
            continue
        a, tx, ty, j, it, cv = _fine_frame(xy[f, :n, 0], xy[f, :n, 1], n, table, roll0[f], t0[f, 0], t0[f, 1],
                                           mode, overlap, tol_um, step_tol_um, max_iter, r_max)
        roll[f], t[f, 0], t[f, 1], rms[f], iters[f], conv[f] = a, tx, ty, j, it, cv
    return roll, t, rms, iters, conv


@nb.njit(cache=True, parallel=True, nogil=True)
def grid_batch(xy, counts, roll, t, table, perimeter, bin_mm, n_bins):
    """Median signed deviation (um) and point count per frame and contour bin: (F, B), (F, B).

    Frames with a non-finite pose are left empty (NaN, 0)."""
    f_count = xy.shape[0]
    med = np.full((f_count, n_bins), np.nan)
    cnt = np.zeros((f_count, n_bins), dtype=np.int64)
    for f in nb.prange(f_count):
        n = counts[f]
        if n == 0 or not (math.isfinite(roll[f]) and math.isfinite(t[f, 0]) and math.isfinite(t[f, 1])):
            continue
        c, s = math.cos(roll[f]), math.sin(roll[f])
        dev = np.empty(n)
        b = np.empty(n, dtype=np.int64)
        out = np.empty(7)
        for i in range(n):
            x = c * xy[f, i, 0] - s * xy[f, i, 1] + t[f, 0]
            y = s * xy[f, i, 0] + c * xy[f, i, 1] + t[f, 1]
            _closest_one(x, y, table, out)
            sk = out[2] % perimeter
            k = int(sk / bin_mm)
            b[i] = k if k < n_bins else n_bins - 1
            dev[i] = 1000.0 * out[3]
        row = cnt[f]
        for i in range(n):
            row[b[i]] += 1
        start = np.zeros(n_bins + 1, dtype=np.int64)
        for k in range(n_bins):
            start[k + 1] = start[k] + row[k]
        fill = start[:-1].copy()
        vals = np.empty(n)
        for i in range(n):
            vals[fill[b[i]]] = dev[i]
            fill[b[i]] += 1
        for k in range(n_bins):
            m = row[k]
            if m == 0:
                continue
            v = np.sort(vals[start[k]:start[k] + m])
            med[f, k] = 0.5 * (v[(m - 1) // 2] + v[m // 2])
    return med, cnt
