"""Wear-aware refinement kernels: the robust fit of one frame's pose with each rail's wear, and its
batch over frames. They implement the NumPy reference :func:`analytics.refine.refine_register_reference`
(the tests compare them); the method is documented in :mod:`analytics.refine`.

A point lies on at most one rail, so its Jacobian row has at most 3 + K non-zero entries (the pose
and its rail's K wear terms): the normal equations are accumulated over those only.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .contour import closest_point
from .fine import kth_smallest
from .jit import parallel_and_serial
from .linalg import solve3, solve_n

__all__ = ["refine_batch", "refine_batch_serial"]


@nb.njit(cache=True, nogil=True)
def _fit_frame(px, py, n, table, rails, k_terms, c_mm, iters, step_tol_um, r_max, gate_mm, inner, ridge,
               max_condition, a, tx, ty):
    """The robust fit of one frame from (a, tx, ty) with ``k_terms`` wear terms per rail.

    Returns roll, tx, ty, chi2 of the wear terms (0 without them or when a solve failed)."""
    npar = 3 + 2 * k_terms
    r = np.empty(n)
    j0 = np.empty(n)
    j1 = np.empty(n)
    j2 = np.empty(n)
    rail = np.empty(n, dtype=np.int64)
    u = np.empty(n)
    w = np.empty(n)
    h = np.empty((npar, npar))
    g = np.empty(npar)
    x = np.zeros(npar)
    row = np.empty(3 + k_terms)
    idx = np.empty(3 + k_terms, dtype=np.int64)
    chi2 = 0.0
    for _ in range(iters):
        c, s = math.cos(a), math.sin(a)
        for i in range(n):
            xx = c * px[i] - s * py[i] + tx
            yy = s * px[i] + c * py[i] + ty
            qx, qy, nx, ny, _, sv, _, seg = closest_point(xx, yy, table, True)
            r[i] = (xx - qx) * nx + (yy - qy) * ny
            j0[i], j1[i], j2[i] = xx * ny - yy * nx, nx, ny
            rail[i] = -1
            u[i] = 0.0
            for k in range(2):
                if seg == int(rails[k, 0]):
                    rail[i] = k
                    uu = 2.0 * (sv - rails[k, 1]) / rails[k, 2] - 1.0
                    u[i] = min(1.0, max(-1.0, uu))
            w[i] = 1.0 if abs(r[i]) < gate_mm else 0.0
        ok = True
        for _ in range(inner):
            for p in range(npar):
                g[p] = 0.0
                for q in range(npar):
                    h[p, q] = 0.0
            for p in range(3, npar):
                h[p, p] = ridge
            for i in range(n):
                wi = w[i]
                if wi == 0.0:
                    continue
                m = 3
                row[0], row[1], row[2] = j0[i], j1[i], j2[i]
                idx[0], idx[1], idx[2] = 0, 1, 2
                if rail[i] >= 0 and k_terms > 0:
                    base = (1.0 - u[i] * u[i])
                    for k in range(k_terms):
                        row[m] = base
                        idx[m] = 3 + rail[i] * k_terms + k
                        base *= u[i]
                        m += 1
                for p in range(m):
                    g[idx[p]] += wi * row[p] * r[i]
                    for q in range(m):
                        h[idx[p], idx[q]] += wi * row[p] * row[q]
            for p in range(npar):
                g[p] = -g[p]
            x, good = solve_n(h, g, npar, max_condition)
            if not good:
                ok = False
                break
            for i in range(n):
                res = r[i] + j0[i] * x[0] + j1[i] * x[1] + j2[i] * x[2]
                if rail[i] >= 0 and k_terms > 0:
                    base = (1.0 - u[i] * u[i])
                    off = 3 + rail[i] * k_terms
                    for k in range(k_terms):
                        res += base * x[off + k]
                        base *= u[i]
                z = res / c_mm
                w[i] = (1.0 - z * z) ** 2 if abs(z) < 1.0 else 0.0
        if not ok:
            return a, tx, ty, 0.0
        if k_terms > 0:  # chi2 = a' S a / sigma^2, S the Schur complement of the pose block
            npw = 2 * k_terms
            hpp = np.empty((3, 3))
            for p in range(3):
                for q in range(3):
                    hpp[p, q] = h[p, q]
            y = np.empty((3, npw))
            col = np.empty(3)
            for q in range(npw):
                for p in range(3):
                    col[p] = h[p, 3 + q]
                sol, _ = solve3(hpp, col)
                for p in range(3):
                    y[p, q] = sol[p]
            sw = 0.0
            swr = 0.0
            for i in range(n):
                if w[i] > 0.0:
                    res = r[i] + j0[i] * x[0] + j1[i] * x[1] + j2[i] * x[2]
                    if rail[i] >= 0:
                        base = (1.0 - u[i] * u[i])
                        off = 3 + rail[i] * k_terms
                        for k in range(k_terms):
                            res += base * x[off + k]
                            base *= u[i]
                    sw += w[i]
                    swr += w[i] * res * res
            sig2 = max(swr / max(sw, 1e-300), 1e-300)
            acc = 0.0
            for p in range(npw):
                for q in range(npw):
                    spq = h[3 + p, 3 + q]
                    for k in range(3):
                        spq -= h[3 + p, k] * y[k, q]
                    acc += x[3 + p] * spq * x[3 + q]
            chi2 = acc / sig2
        theta, dtx, dty = x[0], x[1], x[2]
        ct, st = math.cos(theta), math.sin(theta)
        tx, ty = ct * tx - st * ty + dtx, st * tx + ct * ty + dty
        a += theta
        if 1000.0 * (math.sqrt(dtx * dtx + dty * dty) + abs(theta) * r_max) <= step_tol_um:
            break
    return a, tx, ty, chi2


@nb.njit(cache=True, nogil=True)
def _trimmed_rms_um(px, py, n, table, a, tx, ty, overlap):
    """Trimmed RMS J (eq. 25) of one frame at (a, tx, ty), um."""
    d2 = np.empty(n)
    buf = np.empty(n)
    c, s = math.cos(a), math.sin(a)
    for i in range(n):
        xx = c * px[i] - s * py[i] + tx
        yy = s * px[i] + c * py[i] + ty
        d2[i] = closest_point(xx, yy, table, False)[4]
    k = min(max(int(math.floor(overlap * n)), 3), n)
    thr = kth_smallest(d2, buf, k) if k < n else np.inf
    acc = 0.0
    cnt = 0
    for i in range(n):
        if d2[i] <= thr:
            acc += d2[i]
            cnt += 1
    return math.sqrt(acc / cnt) * 1000.0


def _refine_batch(xy, counts, roll0, t0, table, rails, k_terms, scale_um, wear_chi2, iters, step_tol_um, r_max,
                  overlap, gate_mm, inner, ridge, max_condition):
    """Refine every frame of padded ``xy`` (F, M, 2) from (roll0 (F,), t0 (F, 2)), parallel over frames:
    the fit with ``k_terms`` wear terms per rail (``rails`` (2, 3): segment index, s0, length), refitted
    with the pose alone when its wear terms' chi2 is below ``wear_chi2``.

    Returns roll (F,), t (F, 2), rms_um (F,), wear_fitted (F,) bool."""
    f_count = xy.shape[0]
    roll = np.full(f_count, np.nan)
    t = np.full((f_count, 2), np.nan)
    rms = np.full(f_count, np.nan)
    wear = np.zeros(f_count, dtype=np.bool_)
    c_mm = scale_um * 1e-3
    for f in nb.prange(f_count):
        n = counts[f]
        if n < 3:
            continue
        px, py = xy[f, :n, 0], xy[f, :n, 1]
        a, tx, ty, chi2 = _fit_frame(px, py, n, table, rails, k_terms, c_mm, iters, step_tol_um, r_max, gate_mm,
                                     inner, ridge, max_condition, roll0[f], t0[f, 0], t0[f, 1])
        if k_terms > 0 and chi2 >= wear_chi2:
            wear[f] = True
        elif k_terms > 0:
            a, tx, ty, _ = _fit_frame(px, py, n, table, rails, 0, c_mm, iters, step_tol_um, r_max, gate_mm,
                                      inner, ridge, max_condition, roll0[f], t0[f, 0], t0[f, 1])
        roll[f], t[f, 0], t[f, 1] = a, tx, ty
        rms[f] = _trimmed_rms_um(px, py, n, table, a, tx, ty, overlap)
    return roll, t, rms, wear


refine_batch, refine_batch_serial = parallel_and_serial(_refine_batch)
