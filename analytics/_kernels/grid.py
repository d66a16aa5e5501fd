"""The deviation-grid kernel: median signed deviation per frame and contour bin. It implements the
NumPy reference :func:`analytics.deviation.deviation_grid_reference` (the tests compare them)."""
from __future__ import annotations

import math

import numba as nb
import numpy as np

from .contour import closest_point

__all__ = ["grid_batch"]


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
        for i in range(n):
            x = c * xy[f, i, 0] - s * xy[f, i, 1] + t[f, 0]
            y = s * xy[f, i, 0] + c * xy[f, i, 1] + t[f, 1]
            _, _, _, _, _, sk, dk, _ = closest_point(x, y, table, True)
            k = int((sk % perimeter) / bin_mm)
            b[i] = k if k < n_bins else n_bins - 1
            dev[i] = 1000.0 * dk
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
