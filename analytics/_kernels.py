"""Compiled (numba) kernels for the hot loops; each has a NumPy reference in the public module that
the tests compare it with.

Segment table layout (one row per segment, float64), shared by all kernels:

    0 kind (0 line, 1 arc)   1 s0_mm   2 length_mm
    line: 3 ax 4 ay 5 dx 6 dy            (start point and unit direction)
    arc:  3 cx 4 cy 5 r 6 theta0 7 sign (+1 ccw, -1 cw) 8 span_rad
    9 start x 10 start y 11 end x 12 end y
    13 start pseudo-normal x 14 y 15 end pseudo-normal x 16 y
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

TABLE_WIDTH = 17


@nb.njit(cache=True, fastmath=False, nogil=True)
def _closest_one(px, py, table, out):
    """Closest contour point of (px, py); writes qx, qy, s, signed distance, segment, nx, ny."""
    best = np.inf
    two_pi = 2.0 * math.pi
    for i in range(table.shape[0]):
        row = table[i]
        vertex = 0  # 0 interior, 1 start, 2 end
        if row[0] == 0.0:
            ax, ay, dx, dy, length = row[3], row[4], row[5], row[6], row[2]
            t = (px - ax) * dx + (py - ay) * dy
            if t <= 0.0:
                u = 0.0
                vertex = 1
            elif t >= length:
                u = length
                vertex = 2
            else:
                u = t
            qx = ax + u * dx
            qy = ay + u * dy
            nx, ny = dy, -dx
        else:
            cx, cy, r, th0, sgn, span = row[3], row[4], row[5], row[6], row[7], row[8]
            vx, vy = px - cx, py - cy
            phi = math.atan2(vy, vx)
            rel = (sgn * (phi - th0)) % two_pi
            if rel <= span:
                c, s = math.cos(phi), math.sin(phi)
                qx, qy = cx + r * c, cy + r * s
                u = r * rel
                nx, ny = sgn * c, sgn * s
            else:
                da = (px - row[9]) ** 2 + (py - row[10]) ** 2
                db = (px - row[11]) ** 2 + (py - row[12]) ** 2
                if da <= db:
                    qx, qy, u, vertex = row[9], row[10], 0.0, 1
                else:
                    qx, qy, u, vertex = row[11], row[12], row[2], 2
                nx, ny = 0.0, 0.0
        d2 = (px - qx) ** 2 + (py - qy) ** 2
        if d2 < best:
            best = d2
            if vertex == 1:
                nx, ny = row[13], row[14]
            elif vertex == 2:
                nx, ny = row[15], row[16]
            proj = (px - qx) * nx + (py - qy) * ny
            dist = math.sqrt(d2)
            out[0] = qx
            out[1] = qy
            out[2] = row[1] + u
            out[3] = proj if vertex == 0 else math.copysign(dist, proj)
            out[4] = i
            out[5] = nx
            out[6] = ny


@nb.njit(cache=True, parallel=True, nogil=True)
def closest_points(points, table, perimeter):
    """Closest contour point for N points (N, 2): returns q (N, 2), s (N,), signed d (N,),
    segment (N,) int64, normal (N, 2)."""
    n = points.shape[0]
    q = np.empty((n, 2))
    s = np.empty(n)
    d = np.empty(n)
    seg = np.empty(n, dtype=np.int64)
    nrm = np.empty((n, 2))
    for k in nb.prange(n):
        out = np.empty(7)
        _closest_one(points[k, 0], points[k, 1], table, out)
        q[k, 0], q[k, 1] = out[0], out[1]
        sk = out[2] % perimeter
        s[k] = sk
        d[k] = out[3]
        seg[k] = int(out[4])
        nrm[k, 0], nrm[k, 1] = out[5], out[6]
    return q, s, d, seg, nrm


@nb.njit(cache=True, nogil=True)
def _kth_smallest(values, k):
    """k-th smallest (1-based) of a 1-D array, by selection (the array is copied)."""
    return np.partition(values.copy(), k - 1)[k - 1]


@nb.njit(cache=True, parallel=True, nogil=True)
def tricp_frames(xy, counts, roll0, t0, table, overlap, tol_um, step_tol_um, max_iter, r_max):
    """Trimmed ICP of every frame (the compiled form of ``registration.fine_register_reference``).

    xy (F, M, 2) padded points, counts (F,), start poses roll0 (F,), t0 (F, 2). Returns roll (F,),
    t (F, 2), rms_um (F,), iterations (F,), converged (F,)."""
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
        px = xy[f, :n, 0]
        py = xy[f, :n, 1]
        a, tx, ty = roll0[f], t0[f, 0], t0[f, 1]
        cx = np.empty(n)
        cy = np.empty(n)
        qx = np.empty(n)
        qy = np.empty(n)
        d2 = np.empty(n)
        buf = np.empty(7)
        k = max(int(math.floor(overlap * n)), 3)
        k = min(k, n)
        j_prev = np.inf
        last_step = np.inf
        it = 0
        j = np.nan
        while True:
            c, s = math.cos(a), math.sin(a)
            for i in range(n):
                x = c * px[i] - s * py[i] + tx
                y = s * px[i] + c * py[i] + ty
                _closest_one(x, y, table, buf)
                cx[i], cy[i], qx[i], qy[i] = x, y, buf[0], buf[1]
                d2[i] = (x - buf[0]) ** 2 + (y - buf[1]) ** 2
            thr = _kth_smallest(d2, k) if k < n else np.inf
            cnt = 0
            acc = 0.0
            for i in range(n):
                if d2[i] <= thr:
                    acc += d2[i]
                    cnt += 1
            j = math.sqrt(acc / cnt) * 1000.0
            if (j_prev - j) < tol_um and last_step <= step_tol_um:
                conv[f] = True
                break
            if it >= max_iter:
                break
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
            tx, ty = ct * tx - st * ty + dtx, st * tx + ct * ty + dty
            a += theta
            last_step = 1000.0 * (math.hypot(dtx, dty) + abs(theta) * r_max)
            j_prev = j
            it += 1
        roll[f] = a
        t[f, 0] = tx
        t[f, 1] = ty
        rms[f] = j
        iters[f] = it
    return roll, t, rms, iters, conv
