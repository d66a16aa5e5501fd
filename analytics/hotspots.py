"""Hot spots of the wear-rate map: the fastest-wearing cells grouped into connected areas, so that
one spot is one row (not its five neighbouring cells).

A cell's **excess** is its rate less the general rate at its contour position (the median over the
bore of its contour bin, as the findings remove the general wear), so a rail's even wear, fastest at
the rail's centre line, is not one long hot spot. A cell is **hot** when its excess exceeds
``median + k * 1.4826 * MAD`` of its region's excesses (``k`` = 4 by default) and lies in its region's
top ``top_fraction`` of excesses, and its rate exceeds ``floor_um_per_shot``. Hot cells are labelled into 8-connected areas (``scipy.ndimage.label``)
within one region each; an area of at least ``min_cells`` cells is a :class:`HotSpot` with its z and
s range (cell edges), its peak cell and the mean rate over its cells. Areas are returned fastest
first.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

__all__ = ["HotSpot", "hot_spots"]


@dataclass(frozen=True)
class HotSpot:
    """A connected area of fast-wearing cells: ranges are cell edges (mm), the peak is its fastest
    cell, rates in um/shot."""

    region_index: int
    z_min_mm: float
    z_max_mm: float
    s_min_mm: float
    s_max_mm: float
    z_peak_mm: float
    s_peak_mm: float
    peak_rate_um_per_shot: float
    mean_rate_um_per_shot: float
    n_cells: int


def hot_spots(rate_um_per_shot: np.ndarray, z_mm: np.ndarray, s_mm: np.ndarray, region_index: np.ndarray,
              k: float = 4.0, top_fraction: float = 0.01, floor_um_per_shot: float = 0.0,
              max_spots: int = 10, min_cells: int = 3) -> list[HotSpot]:
    """Hot spots of ``rate_um_per_shot`` (K, B) on nodes ``z_mm`` (K,) (uniform step) and contour bins
    ``s_mm`` (B,) (uniform width) whose regions are ``region_index`` (B,). NaN cells are never hot."""
    r = np.asarray(rate_um_per_shot, float)
    z = np.asarray(z_mm, float)
    s = np.asarray(s_mm, float)
    reg = np.asarray(region_index)
    if r.shape != (z.size, s.size) or reg.shape != (s.size,):
        raise ValueError(f"expected rate (K, B) with z (K,), s (B,), region (B,), got {r.shape}, {z.shape}, "
                         f"{s.shape}, {reg.shape}")
    if not np.isfinite(r).any():
        return []
    with warnings.catch_warnings():  # a contour bin without any rate: NaN, quietly
        warnings.simplefilter("ignore", RuntimeWarning)
        general = np.nanmedian(r, axis=0)
    excess = r - general[None, :]
    dz = float(np.median(np.diff(z))) if z.size > 1 else 1.0
    ds = float(np.median(np.diff(s))) if s.size > 1 else 1.0
    out = []
    for ri in np.unique(reg):
        sub = excess[:, reg == ri]
        fin = sub[np.isfinite(sub)]
        if fin.size == 0:
            continue
        med = float(np.median(fin))
        mad = float(np.median(np.abs(fin - med))) * 1.4826
        cut = max(med + k * mad, float(np.quantile(fin, 1.0 - top_fraction)))
        mask = (np.nan_to_num(excess, nan=-np.inf) > cut) & (np.nan_to_num(r, nan=-np.inf) > floor_um_per_shot) \
            & (reg == ri)[None, :]
        if not mask.any():
            continue
        from scipy import ndimage  # loaded only when there are hot cells to label

        labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
        for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
            if sl is None:
                continue
            rows, cols = np.nonzero(labels[sl] == lab)
            if rows.size < min_cells:
                continue
            rows, cols = rows + sl[0].start, cols + sl[1].start
            vals = r[rows, cols]
            p = int(np.argmax(vals))
            out.append(HotSpot(int(ri), float(z[rows.min()] - dz / 2), float(z[rows.max()] + dz / 2),
                               float(s[cols.min()] - ds / 2), float(s[cols.max()] + ds / 2),
                               float(z[rows[p]]), float(s[cols[p]]), float(vals[p]), float(vals.mean()),
                               int(rows.size)))
    out.sort(key=lambda h: -h.peak_rate_um_per_shot)
    return out[:max_spots]
