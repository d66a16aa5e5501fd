"""Compiled (numba) kernels for the hot loops; each has a NumPy reference in the public module that
the tests compare it with.

Segment table layout (one row per segment, float64), shared by all kernels:

    0 kind (0 line, 1 arc)   1 s0_mm   2 length_mm
    line: 3 ax 4 ay 5 dx 6 dy            (start point and unit direction)
    arc:  3 cx 4 cy 5 r 6 theta0 7 sign (+1 ccw, -1 cw) 8 span_rad
    9 start x 10 start y 11 end x 12 end y
    13 start pseudo-normal x 14 y 15 end pseudo-normal x 16 y
    arc:  17 mid direction x 18 y 19 cos(half span)
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

TABLE_WIDTH = 20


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

