"""Plausibility of a design contour (``bore-profile/1``): degenerate segments, absurd radii, a wrong
scale and self-intersection. Called by :meth:`analytics.profile.BoreProfile.from_dict` once the
segments are built and joined; the bounds are :class:`analytics.plausibility.InputBounds`.

The segments are duck-typed (``kind``, ``start``, ``end``, ``length_mm``, ``centre``, ``radius_mm``,
``theta0_rad``, ``sweep_rad``), so this module does not import :mod:`analytics.profile`.
"""
from __future__ import annotations

import numpy as np

from .errors import ProfileError
from .plausibility import DEFAULT_BOUNDS, InputBounds

__all__ = ["MAX_EDGES_PER_ARC", "contour_polyline", "check_contour"]

#: Each arc is tested as a polyline of at most this many chords (sagitta <= 1.5 um for a 60 mm
#: radius over 50 degrees; the profile is at most ``max_profile_segments`` segments).
MAX_EDGES_PER_ARC = 64


def contour_polyline(segments) -> tuple[np.ndarray, np.ndarray]:
    """The closed contour as a polyline: vertices (E, 2) mm (edge i runs from vertex i to vertex
    i + 1, the last back to vertex 0) and the segment index of each edge (E,)."""
    pts, owner = [], []
    for i, s in enumerate(segments):
        if s.kind == "line":
            pts.append(np.asarray([s.start], float))
            owner.append(np.array([i]))
            continue
        n = int(np.clip(np.ceil(abs(np.rad2deg(s.sweep_rad)) / 2.0), 2, MAX_EDGES_PER_ARC))
        th = s.theta0_rad + s.sweep_rad * np.arange(n) / n
        pts.append(np.asarray(s.centre) + s.radius_mm * np.stack([np.cos(th), np.sin(th)], axis=1))
        owner.append(np.full(n, i))
    return np.concatenate(pts), np.concatenate(owner)


def _crossings(v: np.ndarray) -> tuple[int, int] | None:
    """The first pair of non-adjacent edges (i, j) of the closed polyline ``v`` that cross."""
    a, b = v, np.roll(v, -1, axis=0)
    e = len(v)
    idx = np.arange(e)

    def orient(p, q, r):
        return (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])

    for start in range(0, e, 256):
        rows = idx[start:start + 256]
        p1, p2 = a[rows][:, None], b[rows][:, None]
        q1, q2 = a[None], b[None]
        d1, d2 = orient(q1, q2, p1), orient(q1, q2, p2)
        d3, d4 = orient(p1, p2, q1), orient(p1, p2, q2)
        cross = (d1 * d2 < 0) & (d3 * d4 < 0)
        gap = np.abs(rows[:, None] - idx[None])
        cross &= (gap > 1) & (gap < e - 1)
        hit = np.argwhere(cross)
        if hit.size:
            i, j = hit[0]
            return int(rows[i]), int(j)
    return None


def check_contour(segments, bounds: InputBounds = DEFAULT_BOUNDS) -> None:
    """Refuse (ProfileError naming the field) a contour that cannot be a bore: more than
    ``max_profile_segments`` segments, a segment shorter than ``min_segment_mm``, an arc of radius
    beyond ``max_arc_radius_mm``, a bounding box outside ``min/max_profile_extent_mm``, or two
    segments that cross."""
    if len(segments) > bounds.max_profile_segments:
        raise ProfileError(f"expected at most {bounds.max_profile_segments} segments, got {len(segments)}",
                           field="segments")
    for i, s in enumerate(segments):
        if s.kind == "arc" and s.radius_mm > bounds.max_arc_radius_mm:
            raise ProfileError(f"expected a radius of at most {bounds.max_arc_radius_mm:g} mm, got {s.radius_mm:g}",
                               field=f"segments[{i}].radius")
        if not s.length_mm >= bounds.min_segment_mm:
            raise ProfileError(f"degenerate {s.kind}: {s.length_mm:.3g} mm long (at least {bounds.min_segment_mm:g} mm)",
                               field=f"segments[{i}]")
    v, owner = contour_polyline(segments)
    span = v.max(axis=0) - v.min(axis=0)
    extent = float(span.max())
    if not bounds.min_profile_extent_mm <= extent <= bounds.max_profile_extent_mm:
        raise ProfileError(f"the contour spans {extent:.6g} mm; expected {bounds.min_profile_extent_mm:g} to "
                           f"{bounds.max_profile_extent_mm:g} mm (a profile in other units than mm?)", field="segments")
    hit = _crossings(v)
    if hit is not None:
        i, j = sorted((int(owner[hit[0]]), int(owner[hit[1]])))
        where = f"segments[{i}] crosses segments[{j}]" if i != j else f"segments[{i}] crosses itself"
        raise ProfileError(f"the contour intersects itself: {where}", field=f"segments[{j}]")
