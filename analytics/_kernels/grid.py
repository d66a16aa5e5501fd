"""The deviation-grid kernel: per frame and contour bin, the median signed deviation of the points
that are not glints, their count and spread. It implements the NumPy reference
:func:`analytics.deviation.deviation_grid_reference` (the tests compare them); the rules (bins per
segment, the glint test) are documented in :mod:`analytics.bins` and :mod:`analytics.deviation`."""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .contour import closest_point
from .layout import S0

__all__ = ["grid_batch", "MAD_TO_SIGMA"]

MAD_TO_SIGMA = 1.482602218505602  # 1 / Phi^-1(3/4): MAD of a normal sample -> its sigma


@nb.njit(cache=True, nogil=True, inline="always")
def _sorted_median(buf, lo, m):
    """Median of buf[lo:lo + m], sorted in place (insertion sort: cells hold a few points)."""
    for p in range(lo + 1, lo + m):
        cur = buf[p]
        q = p - 1
        while q >= lo and buf[q] > cur:
            buf[q + 1] = buf[q]
            q -= 1
        buf[q + 1] = cur
    return 0.5 * (buf[lo + (m - 1) // 2] + buf[lo + m // 2])


@nb.njit(cache=True, parallel=True, nogil=True)
def grid_batch(xy, counts, roll, t, table, perimeter, bin_mm, first_bin, seg_bins, n_bins,
               glint_um, reach_mm, neighbours):
    """Per frame and contour bin (F, B): median deviation (um) of the kept points, their count, their
    spread (1.4826 x MAD, um); and per frame (F,) the number of glints dropped.

    Frames with a non-finite pose are left empty (NaN, 0)."""
    f_count = xy.shape[0]
    med = np.full((f_count, n_bins), np.nan)
    spread = np.full((f_count, n_bins), np.nan)
    cnt = np.zeros((f_count, n_bins), dtype=np.int64)
    n_glints = np.zeros(f_count, dtype=np.int64)
    for f in nb.prange(f_count):
        n = counts[f]
        if n == 0 or not (math.isfinite(roll[f]) and math.isfinite(t[f, 0]) and math.isfinite(t[f, 1])):
            continue
        c, s = math.cos(roll[f]), math.sin(roll[f])
        dev = np.empty(n)
        sv = np.empty(n)
        b = np.empty(n, dtype=np.int64)
        for i in range(n):
            x = c * xy[f, i, 0] - s * xy[f, i, 1] + t[f, 0]
            y = s * xy[f, i, 0] + c * xy[f, i, 1] + t[f, 1]
            _, _, _, _, _, sk, dk, seg = closest_point(x, y, table, True)
            k = int((sk - table[seg, S0]) / bin_mm)
            if k < 0:
                k = 0
            if k >= seg_bins[seg]:
                k = seg_bins[seg] - 1
            b[i] = first_bin[seg] + k
            sv[i] = sk % perimeter
            dev[i] = 1000.0 * dk
        # counting sort by bin, then by s within each bin (stable insertion sort): contour order
        row = np.zeros(n_bins, dtype=np.int64)
        for i in range(n):
            row[b[i]] += 1
        start = np.zeros(n_bins + 1, dtype=np.int64)
        for k in range(n_bins):
            start[k + 1] = start[k] + row[k]
        fill = start[:-1].copy()
        order = np.empty(n, dtype=np.int64)
        for i in range(n):
            order[fill[b[i]]] = i
            fill[b[i]] += 1
        for k in range(n_bins):
            for p in range(start[k] + 1, start[k + 1]):
                cur = order[p]
                q = p - 1
                while q >= start[k] and sv[order[q]] > sv[cur]:
                    order[q + 1] = order[q]
                    q -= 1
                order[q + 1] = cur
        od = np.empty(n)
        osv = np.empty(n)
        for p in range(n):
            od[p] = dev[order[p]]
            osv[p] = sv[order[p]]
        # glints: a point none of whose near contour neighbours (within reach_mm) agrees with it
        keep = np.ones(n, dtype=np.bool_)
        for p in range(n):
            agree = False
            near = False
            for side in (-1, 1):
                for j in range(1, neighbours + 1):
                    if j >= n:
                        break
                    q = p + side * j
                    if q < 0:
                        q += n
                    elif q >= n:
                        q -= n
                    d = abs(osv[q] - osv[p])
                    d = min(d, perimeter - d)
                    if d > reach_mm:
                        break
                    near = True
                    if abs(od[q] - od[p]) <= glint_um:
                        agree = True
            if near and not agree:
                keep[p] = False
                n_glints[f] += 1
        buf = np.empty(n)
        for k in range(n_bins):
            lo = start[k]
            m = 0
            for p in range(start[k], start[k + 1]):
                if keep[p]:
                    buf[lo + m] = od[p]
                    m += 1
            cnt[f, k] = m
            if m == 0:
                continue
            mk = _sorted_median(buf, lo, m)
            med[f, k] = mk
            for p in range(lo, lo + m):
                buf[p] = abs(buf[p] - mk)
            spread[f, k] = MAD_TO_SIGMA * _sorted_median(buf, lo, m)
    return med, cnt, spread, n_glints
