"""A run in three dimensions: registered points and the deviation grid as a bore surface, in bore
coordinates (x, y across the bore, z along it from the breech datum; all mm), with per-vertex
deviation colours. Pure arrays in and out; ``pipelines.export`` reads the store and writes files.

**Points.** ``p_bore = R(roll) @ p_plane + (tx, ty)`` per frame (the run-format's pose), ``z`` the
frame's axial position (eq. 4). Each point's deviation is either its *cell's* value of the stored
deviation grid (the median of the points of its frame and contour bin: the number the store, the
report and the mesh show; NaN for a point whose cell is empty) or its own signed distance to the
design contour (``point``: noisy, about the 10 um of the sensor).

**Mesh.** One vertex per non-empty grid cell, at the design contour point of the bin's centre
``s_mm`` in the frame's plane ``z_mm`` (optionally moved along the outward normal by
``displace`` times the deviation, so that wear shows as relief). Neighbouring cells (next frame
along z, next bin along the contour, which is closed: the last bin neighbours the first) make two
triangles per quad; a triangle is kept when all three of its cells exist, so empty cells are holes.
Triangles are wound so that their normals point outward (the design contour is counter-clockwise
and z increases with the row).

**Colours.** :func:`deviation_rgb`: matplotlib's ``RdBu_r`` (ColorBrewer RdBu, reversed; the same
map as the report's deviation map), linear from ``-range_um`` (deposit, dark blue) through 0
(white) to ``+range_um`` (wear, dark red), clipped beyond; no value (NaN) is mid grey.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .profile import BoreProfile

__all__ = ["RDBU_R", "NO_VALUE_RGB", "BoreMesh", "deviation_rgb", "default_range_um", "bore_points",
           "cell_lookup", "deviation_mesh"]

#: matplotlib's RdBu_r anchors (ColorBrewer RdBu, 11 classes, reversed): -range ... 0 ... +range
RDBU_R = np.array([[0x05, 0x30, 0x61], [0x21, 0x66, 0xac], [0x43, 0x93, 0xc3], [0x92, 0xc5, 0xde],
                   [0xd1, 0xe5, 0xf0], [0xf7, 0xf7, 0xf7], [0xfd, 0xdb, 0xc7], [0xf4, 0xa5, 0x82],
                   [0xd6, 0x60, 0x4d], [0xb2, 0x18, 0x2b], [0x67, 0x00, 0x1f]], dtype=float) / 255.0
#: the colour of a point without a deviation value (its grid cell is empty)
NO_VALUE_RGB = np.array([0.5, 0.5, 0.5])


def default_range_um(deviation_um: np.ndarray) -> float:
    """The colour range the report's deviation map uses: the 99.5th percentile of |deviation| (1 um
    when there is no value)."""
    v = np.abs(np.asarray(deviation_um, dtype=float))
    v = v[np.isfinite(v)]
    r = float(np.percentile(v, 99.5)) if v.size else 0.0
    return r if r > 0 else 1.0


def deviation_rgb(deviation_um: np.ndarray, range_um: float) -> np.ndarray:
    """Colours (N, 3) in [0, 1] of deviations (N,) on :data:`RDBU_R` over [-range_um, +range_um]."""
    if not range_um > 0:
        raise ValueError(f"range_um must be positive, got {range_um}")
    d = np.asarray(deviation_um, dtype=float).ravel()
    t = np.clip((d + range_um) / (2.0 * range_um), 0.0, 1.0)
    x = np.linspace(0.0, 1.0, len(RDBU_R))
    ok = np.isfinite(d)
    out = np.empty((d.size, 3))
    for k in range(3):
        out[:, k] = np.interp(np.where(ok, t, 0.5), x, RDBU_R[:, k])
    out[~ok] = NO_VALUE_RGB
    return out


def bore_points(xy_plane: np.ndarray, frame_pos: np.ndarray, roll_rad: np.ndarray, t_mm: np.ndarray,
                z_mm: np.ndarray) -> np.ndarray:
    """Points (N, 2) in the laser plane of frames ``frame_pos`` (N,) -> (N, 3) bore coordinates,
    with the poses ``roll_rad`` (F,), ``t_mm`` (F, 2) and axial positions ``z_mm`` (F,) of the frames."""
    p = np.asarray(xy_plane, dtype=float)
    f = np.asarray(frame_pos)
    c, s = np.cos(roll_rad)[f], np.sin(roll_rad)[f]
    t = np.asarray(t_mm, dtype=float)
    return np.column_stack([c * p[:, 0] - s * p[:, 1] + t[f, 0], s * p[:, 0] + c * p[:, 1] + t[f, 1],
                            np.asarray(z_mm, dtype=float)[f]])


def cell_lookup(cell_frame: np.ndarray, cell_bin: np.ndarray, cell_value: np.ndarray,
                frame: np.ndarray, bin_: np.ndarray) -> np.ndarray:
    """The value of cell (``frame``, ``bin_``) (N,) among the cells (K,), NaN where there is none."""
    span = int(max(np.max(cell_bin, initial=0), np.max(bin_, initial=0))) + 1
    keys = np.asarray(cell_frame, np.int64) * span + np.asarray(cell_bin, np.int64)
    order = np.argsort(keys, kind="stable")
    keys = keys[order]
    want = np.asarray(frame, np.int64) * span + np.asarray(bin_, np.int64)
    pos = np.clip(np.searchsorted(keys, want), 0, max(keys.size - 1, 0))
    out = np.full(want.size, np.nan)
    if keys.size:
        hit = keys[pos] == want
        out[hit] = np.asarray(cell_value, dtype=float)[order][pos[hit]]
    return out


@dataclass(frozen=True)
class BoreMesh:
    """The deviation grid as a triangulated surface: ``vertices_mm`` (V, 3), ``triangles`` (T, 3)
    int32 indices into the vertices, ``normals`` (V, 3) the design surface's outward unit normals,
    and per vertex (in the order of the cells given) its cell's ``frame`` (V,), ``bin`` (V,) and
    ``deviation_um`` (V,)."""

    vertices_mm: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    frame: np.ndarray
    bin: np.ndarray
    deviation_um: np.ndarray

    @property
    def n_vertices(self) -> int:
        return int(self.vertices_mm.shape[0])


def deviation_mesh(profile: BoreProfile, frame: np.ndarray, z_mm: np.ndarray, bin_: np.ndarray,
                   s_mm: np.ndarray, deviation_um: np.ndarray, n_bins: int, displace: float = 0.0) -> BoreMesh:
    """The surface of the grid cells (K,) (``frame``, its ``z_mm``, contour ``bin_`` of ``n_bins``
    and its centre ``s_mm``, ``deviation_um``); vertex i is cell i. ``displace`` moves each vertex
    outward by ``displace * deviation_um / 1000`` mm (0: on the design contour)."""
    frame = np.asarray(frame, np.int64)
    bin_ = np.asarray(bin_, np.int64)
    dev = np.asarray(deviation_um, dtype=float)
    z = np.asarray(z_mm, dtype=float)
    pts, nrm = profile.point_at(np.asarray(s_mm, dtype=float))
    xy = pts + nrm * (displace * dev / 1000.0)[:, None] if displace else pts
    vertices = np.column_stack([xy, z])
    # rows: the frames ordered by z (z increases along the bore, so triangles face outward)
    frames_u, first = np.unique(frame, return_index=True)
    rank = np.argsort(z[first], kind="stable")
    row_of = np.empty(frames_u.size, np.int64)
    row_of[rank] = np.arange(frames_u.size)
    row = row_of[np.searchsorted(frames_u, frame)]
    idx = np.full((frames_u.size, n_bins), -1, np.int64)
    idx[row, bin_] = np.arange(frame.size)
    tris = np.zeros((0, 3), np.int64)
    if frames_u.size > 1 and n_bins > 1:
        a, b = idx[:-1], np.roll(idx[:-1], -1, axis=1)      # (r, k), (r, k+1)
        c, d = idx[1:], np.roll(idx[1:], -1, axis=1)        # (r+1, k), (r+1, k+1)
        if n_bins == 2:  # the wrap quad would repeat the other one
            a, b, c, d = a[:, :1], b[:, :1], c[:, :1], d[:, :1]
        t1 = np.stack([a, b, c], axis=-1).reshape(-1, 3)
        t2 = np.stack([b, d, c], axis=-1).reshape(-1, 3)
        tris = np.concatenate([t1, t2])
        tris = tris[(tris >= 0).all(axis=1)]
    normals = np.column_stack([nrm, np.zeros(frame.size)])
    return BoreMesh(vertices, tris.astype(np.int32), normals, frame, bin_, dev)
