"""Small dense linear algebra shared by the coarse fits and the fine solver."""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["solve3", "solve_n"]


@nb.njit(cache=True, nogil=True)
def solve3(m, b):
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
def solve_n(m, b, n, max_condition):
    """Solve the leading n x n system ``m[:n, :n] x = b[:n]`` by Gaussian elimination with partial
    pivoting; ok False when a pivot falls below ``1 / max_condition`` of the largest entry."""
    a = np.empty((n, n + 1))
    scale = 0.0
    for i in range(n):
        for j in range(n):
            a[i, j] = m[i, j]
            scale = max(scale, abs(m[i, j]))
        a[i, n] = b[i]
    x = np.zeros(n)
    if scale == 0.0:
        return x, False
    for c in range(n):
        p = c
        for r in range(c + 1, n):
            if abs(a[r, c]) > abs(a[p, c]):
                p = r
        if abs(a[p, c]) <= scale / max_condition:
            return np.zeros(n), False
        if p != c:
            for j in range(n + 1):
                a[c, j], a[p, j] = a[p, j], a[c, j]
        for r in range(c + 1, n):
            f = a[r, c] / a[c, c]
            for j in range(c, n + 1):
                a[r, j] -= f * a[c, j]
    for c in range(n - 1, -1, -1):
        s = a[c, n]
        for j in range(c + 1, n):
            s -= a[c, j] * x[j]
        x[c] = s / a[c, c]
    return x, True
