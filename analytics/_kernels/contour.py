"""The closest point on the design contour: one routine for every kernel, and its batch over points.

:func:`closest_point` is compiled with ``inline="always"``: numba copies it into each caller, where
it is compiled with the caller's options. So one definition serves every kernel (:func:`closest_points`,
the deviation grid, the ICP solvers of :mod:`.fine`, the refinement), and with
``full=False`` (the ICP needs no contour coordinate) the branch computing it is compiled out.

Arc interior test without trigonometry: the unit vector u from the centre lies on the arc iff
``u . mid >= cos(span / 2)`` (``mid`` the arc's mid direction; valid for any span below 360
degrees). The table's columns are named in :mod:`.layout` (re-exported here).
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .layout import (AX, AY, COS_HALF_SPAN, CX, CY, DX, DY, END_NX, END_NY, END_X, END_Y, KIND, KIND_ARC,
                     KIND_LINE, LENGTH, MID_X, MID_Y, RADIUS, S0, SIGN, SPAN, START_NX, START_NY, START_X,
                     START_Y, TABLE_WIDTH, THETA0, segment_table)

__all__ = ["closest_point", "closest_points", "segment_table", "TABLE_WIDTH", "KIND", "KIND_LINE", "KIND_ARC",
           "S0", "LENGTH", "AX", "AY", "DX", "DY", "CX", "CY", "RADIUS", "THETA0", "SIGN", "SPAN", "START_X",
           "START_Y", "END_X", "END_Y", "START_NX", "START_NY", "END_NX", "END_NY", "MID_X", "MID_Y",
           "COS_HALF_SPAN"]

TWO_PI = 2.0 * math.pi


@nb.njit(cache=True, nogil=True, inline="always")
def closest_point(px, py, table, full):
    """Closest contour point of (px, py): ``(qx, qy, nx, ny, d2, s, signed, segment)``.

    ``n`` is the interior normal of the segment, or the vertex pseudo-normal when q is a segment end;
    ``d2 = |p - q|^2``. With ``full`` also the contour coordinate ``s`` (mm, not wrapped) and the
    signed deviation: ``(p - q) . n`` at an interior point, ``|p - q|`` signed by the pseudo-normal at
    a vertex (positive outside); without, both are 0."""
    best = np.inf
    bqx = bqy = bnx = bny = bs = bsigned = 0.0
    bseg = 0
    for i in range(table.shape[0]):
        row = table[i]
        vertex = 0  # 0 interior, 1 start, 2 end
        u = 0.0
        if row[KIND] == KIND_LINE:
            length = row[LENGTH]
            t = (px - row[AX]) * row[DX] + (py - row[AY]) * row[DY]
            if t <= 0.0:
                t = 0.0
                vertex = 1
            elif t >= length:
                t = length
                vertex = 2
            qx = row[AX] + t * row[DX]
            qy = row[AY] + t * row[DY]
            nx, ny = row[DY], -row[DX]
            u = t
        else:
            cx, cy, r, sgn = row[CX], row[CY], row[RADIUS], row[SIGN]
            vx, vy = px - cx, py - cy
            rho = math.sqrt(vx * vx + vy * vy)
            if rho > 0.0:
                ux, uy = vx / rho, vy / rho
            else:
                ux, uy = row[MID_X], row[MID_Y]
            if ux * row[MID_X] + uy * row[MID_Y] >= row[COS_HALF_SPAN]:
                qx, qy = cx + r * ux, cy + r * uy
                nx, ny = sgn * ux, sgn * uy
                if full:
                    rel = (sgn * (math.atan2(uy, ux) - row[THETA0])) % TWO_PI
                    if rel > row[SPAN]:  # on a boundary, up to rounding: the nearer end
                        rel = row[SPAN] if rel - row[SPAN] < TWO_PI - rel else 0.0
                    u = r * rel
            else:
                da = (px - row[START_X]) ** 2 + (py - row[START_Y]) ** 2
                db = (px - row[END_X]) ** 2 + (py - row[END_Y]) ** 2
                if da <= db:
                    qx, qy, vertex = row[START_X], row[START_Y], 1
                else:
                    qx, qy, vertex, u = row[END_X], row[END_Y], 2, row[LENGTH]
                nx, ny = 0.0, 0.0
        d2 = (px - qx) ** 2 + (py - qy) ** 2
        if d2 < best:
            best = d2
            if vertex == 1:
                nx, ny = row[START_NX], row[START_NY]
            elif vertex == 2:
                nx, ny = row[END_NX], row[END_NY]
            bqx, bqy, bnx, bny, bseg = qx, qy, nx, ny, i
            if full:
                proj = (px - qx) * nx + (py - qy) * ny
                bsigned = proj if vertex == 0 else math.copysign(math.sqrt(d2), proj)
                bs = row[S0] + u
    return bqx, bqy, bnx, bny, best, bs, bsigned, bseg


@nb.njit(cache=True, parallel=True, nogil=True)
def closest_points(points, table, perimeter):
    """Closest contour point for N points (N, 2): returns q (N, 2), s (N,) in [0, perimeter),
    signed d (N,), segment (N,) int64, normal (N, 2)."""
    n = points.shape[0]
    q = np.empty((n, 2))
    s = np.empty(n)
    d = np.empty(n)
    seg = np.empty(n, dtype=np.int64)
    nrm = np.empty((n, 2))
    for k in nb.prange(n):
        qx, qy, nx, ny, _, sk, dk, i = closest_point(points[k, 0], points[k, 1], table, True)
        q[k, 0], q[k, 1] = qx, qy
        s[k] = sk % perimeter
        d[k] = dk
        seg[k] = i
        nrm[k, 0], nrm[k, 1] = nx, ny
    return q, s, d, seg, nrm
