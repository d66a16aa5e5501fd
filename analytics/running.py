"""Medians over frames: a masked median along an axis, the running median of a run's frames in
axial order (the grid refinement's smoothing along z, :mod:`analytics.gridrefine`), and the robust
spread they give."""
from __future__ import annotations

import numpy as np

__all__ = ["MAD_TO_SIGMA", "masked_median", "robust_sd", "running_median"]

#: 1 / Phi^-1(3/4): the median absolute deviation of a normal sample -> its sigma (the compiled
#: kernels keep their own copy, ``analytics._kernels.grid.MAD_TO_SIGMA``)
MAD_TO_SIGMA = 1.482602218505602


def masked_median(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Median over the last axis of ``values`` where ``valid`` (NaN where none is): one sort."""
    n = valid.sum(-1)
    srt = np.sort(np.where(valid, values, np.inf), axis=-1)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(srt, np.maximum(n // 2, 0)[..., None], -1)[..., 0]
    return np.where(n > 0, 0.5 * (lo + hi), np.nan)


def running_median(values: np.ndarray, window: int, order: np.ndarray | None = None,
                   valid: np.ndarray | None = None) -> np.ndarray:
    """Running median of ``values`` (F,) or (F, P) over ``window`` frames (centred) in ``order``
    (default frame order); frames not ``valid`` (or NaN) take no part but get a value; the window
    shrinks at the run's ends; NaN where a window holds no valid frame."""
    v = np.asarray(values, dtype=float)
    squeeze = v.ndim == 1
    v = v.reshape(v.shape[0], -1)
    f = v.shape[0]
    order = np.arange(f) if order is None else np.asarray(order)
    vs = v[order]
    ok = np.isfinite(vs)
    if valid is not None:
        ok &= np.asarray(valid)[order][:, None]
    half = max(int(window) // 2, 0)
    pad = np.zeros((half, vs.shape[1]))
    vp = np.concatenate([pad, np.where(ok, vs, 0.0), pad])
    okp = np.concatenate([pad.astype(bool), ok, pad.astype(bool)])
    win = np.lib.stride_tricks.sliding_window_view(vp, 2 * half + 1, axis=0)      # (F, P, w)
    wok = np.lib.stride_tricks.sliding_window_view(okp, 2 * half + 1, axis=0)
    med = masked_median(win, wok)
    out = np.empty_like(med)
    out[order] = med
    return out[:, 0] if squeeze else out


def robust_sd(x: np.ndarray) -> np.ndarray:
    """``MAD_TO_SIGMA`` x the median absolute deviation about the median, along axis 0."""
    return MAD_TO_SIGMA * np.median(np.abs(x - np.median(x, 0)), 0)
