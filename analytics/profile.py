"""Design bore profile (``bore-profile/1``): validation and vectorised contour geometry.

A profile is a closed contour of line and arc segments traversed counter-clockwise (bore interior
on the left). For any number of points this module gives the closest contour point, the signed
deviation (positive outside the contour), the contour coordinate ``s_mm`` (arc length from the start
of the first segment), the region label and the outward normal.

Nothing about the geometry is hard-coded: rails may be concave (arc centre inside the bore) or
convex (centre outside), of any radius, and any number of other segments may appear.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from ._kernels import by_engine, load
from ._kernels.layout import segment_table
from .errors import ProfileError
from .plausibility import DEFAULT_BOUNDS, InputBounds
from .profile_checks import check_contour
from .tolerances import CONTINUITY_MM, MIN_CONTOUR_AREA_MM2

__all__ = ["FORMAT", "RAIL_REGIONS", "Segment", "RailGeometry", "Closest", "BoreProfile"]

FORMAT = "bore-profile/1"
RAIL_REGIONS = ("upper_rail", "lower_rail")
TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Segment:
    """One contour segment. Angles in radians; ``sweep_rad`` is signed (negative = clockwise)."""

    kind: str  # "arc" or "line"
    region: str
    start: tuple[float, float]
    end: tuple[float, float]
    length_mm: float
    s0_mm: float
    centre: tuple[float, float] | None = None
    radius_mm: float | None = None
    theta0_rad: float | None = None
    sweep_rad: float | None = None

    @property
    def s1_mm(self) -> float:
        return self.s0_mm + self.length_mm

    def point_at(self, u_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and outward normals at arc length ``u_mm`` (shape (N,)) from this segment's start.

        Returns two (N, 2) arrays (mm, unit vectors).
        """
        u = np.asarray(u_mm, dtype=float)
        if self.kind == "line":
            a = np.asarray(self.start)
            d = (np.asarray(self.end) - a) / self.length_mm
            pts = a + u[:, None] * d
            n = np.broadcast_to(np.array([d[1], -d[0]]), pts.shape).copy()
            return pts, n
        sgn = np.sign(self.sweep_rad)
        th = self.theta0_rad + sgn * u / self.radius_mm
        radial = np.stack([np.cos(th), np.sin(th)], axis=-1)
        pts = np.asarray(self.centre) + self.radius_mm * radial
        return pts, sgn * radial


@dataclass(frozen=True)
class RailGeometry:
    """A rail arc as the coarse registration sees it (eq. 16-21).

    ``apex`` is the arc's mid point, ``tangent`` the direction of travel there and ``normal`` the
    outward normal; the rail-local frame is (xi along ``tangent``, eta along ``normal``) about
    ``apex``. ``concave`` is True when the arc centre lies inside the bore.
    """

    region: str
    segment: int
    centre: tuple[float, float]
    radius_mm: float
    apex: tuple[float, float]
    tangent: tuple[float, float]
    normal: tuple[float, float]
    concave: bool
    half_chord_mm: float


@dataclass(frozen=True)
class Closest:
    """Closest-point query result for N points.

    Attributes: ``point`` (N, 2) mm on the contour; ``s_mm`` (N,) contour coordinate;
    ``distance_mm`` (N,) signed deviation, positive outside the contour; ``segment`` (N,) int index;
    ``normal`` (N, 2) outward unit normal (at a vertex, the normalised mean of the two adjacent
    segments' normals, which keeps the sign right at corners).
    """

    point: np.ndarray
    s_mm: np.ndarray
    distance_mm: np.ndarray
    segment: np.ndarray
    normal: np.ndarray


def _num(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ProfileError(f"expected a finite number, got {value!r}", field=field)
    return float(value)


def _pt(value: Any, field: str) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ProfileError(f"expected a point [x, y] in mm, got {value!r}", field=field)
    return (_num(value[0], f"{field}[0]"), _num(value[1], f"{field}[1]"))


def _arc_area_term(c, r, th0, th1) -> float:
    """0.5 * integral of (x dy - y dx) along an arc from th0 to th1 (Green's theorem)."""
    return 0.5 * (r * c[0] * (np.sin(th1) - np.sin(th0)) - r * c[1] * (np.cos(th1) - np.cos(th0))
                  + r * r * (th1 - th0))


class BoreProfile:
    """A validated design profile. Build with :meth:`from_dict`."""

    def __init__(self, name: str, segments: Sequence[Segment], source: Mapping[str, Any]):
        self.name = name
        self.segments: tuple[Segment, ...] = tuple(segments)
        self.perimeter_mm = float(sum(s.length_mm for s in self.segments))
        self._source = dict(source)
        self.regions: tuple[str, ...] = tuple(dict.fromkeys(s.region for s in self.segments))
        self.segment_region = np.array([self.regions.index(s.region) for s in self.segments])
        self.junctions_s_mm = np.array([s.s0_mm for s in self.segments])
        self._vertex_normals = self._pseudo_normals()
        #: the segments as the kernels' table (columns named in :mod:`analytics._kernels.layout`)
        self.segment_table = segment_table(self.segments, self._vertex_normals)
        #: per-profile memo of derived data (rail models, bounds) used by the registration
        self.cache: dict = {}
        self.rails: dict[str, RailGeometry] = {r: self._rail(r) for r in RAIL_REGIONS}
        self.area_mm2 = self._area()
        self.centroid = self._centroid()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dict(cls, doc: Mapping[str, Any], bounds: InputBounds = DEFAULT_BOUNDS) -> "BoreProfile":
        """Validate a parsed ``bore-profile/1`` document and build the profile.

        Raises :class:`ProfileError` naming the field when the document is malformed, the contour is
        not closed or not counter-clockwise, it does not have exactly one ``upper_rail`` and one
        ``lower_rail`` arc, or it is implausible (:func:`analytics.profile_checks.check_contour`:
        degenerate segments, absurd radii or extent, self-intersection).
        """
        if not isinstance(doc, Mapping):
            raise ProfileError("expected a JSON object")
        if doc.get("format") != FORMAT:
            raise ProfileError(f"expected '{FORMAT}', got {doc.get('format')!r}", field="format")
        if doc.get("units", "mm") != "mm":
            raise ProfileError(f"expected 'mm', got {doc.get('units')!r}", field="units")
        name = doc.get("name")
        if not isinstance(name, str) or not name:
            raise ProfileError("expected a non-empty string", field="name")
        raw = doc.get("segments")
        if not isinstance(raw, list) or len(raw) < 2:
            raise ProfileError("expected a list of at least 2 segments", field="segments")

        segments: list[Segment] = []
        s0 = 0.0
        for i, seg in enumerate(raw):
            f = f"segments[{i}]"
            if not isinstance(seg, Mapping):
                raise ProfileError("expected an object", field=f)
            region = seg.get("region")
            if not isinstance(region, str) or not region:
                raise ProfileError("expected a non-empty string", field=f"{f}.region")
            kind = seg.get("type")
            if kind == "line":
                a, b = _pt(seg.get("start"), f"{f}.start"), _pt(seg.get("end"), f"{f}.end")
                length = float(np.hypot(b[0] - a[0], b[1] - a[1]))
                if length <= CONTINUITY_MM:
                    raise ProfileError("line has zero length", field=f)
                segments.append(Segment("line", region, a, b, length, s0))
            elif kind == "arc":
                c = _pt(seg.get("center"), f"{f}.center")
                r = _num(seg.get("radius"), f"{f}.radius")
                if r <= 0:
                    raise ProfileError(f"expected a positive radius in mm, got {r}", field=f"{f}.radius")
                d0 = _num(seg.get("start_deg"), f"{f}.start_deg")
                d1 = _num(seg.get("end_deg"), f"{f}.end_deg")
                sweep = np.deg2rad(d1 - d0)
                if sweep == 0 or abs(sweep) >= TWO_PI:
                    raise ProfileError(f"expected 0 < |end_deg - start_deg| < 360, got {d1 - d0}",
                                       field=f"{f}.end_deg")
                th0, th1 = np.deg2rad(d0), np.deg2rad(d1)
                a = (c[0] + r * np.cos(th0), c[1] + r * np.sin(th0))
                b = (c[0] + r * np.cos(th1), c[1] + r * np.sin(th1))
                segments.append(Segment("arc", region, a, b, float(r * abs(sweep)), s0,
                                        centre=c, radius_mm=r, theta0_rad=float(th0),
                                        sweep_rad=float(sweep)))
            else:
                raise ProfileError(f"expected 'arc' or 'line', got {kind!r}", field=f"{f}.type")
            s0 += segments[-1].length_mm

        n = len(segments)
        for i in range(n):
            prev, cur = segments[i - 1], segments[i]
            gap = float(np.hypot(prev.end[0] - cur.start[0], prev.end[1] - cur.start[1]))
            if gap > CONTINUITY_MM:
                which = "the last segment does not end at the first one's start (contour not closed)" \
                    if i == 0 else f"does not start where segments[{i - 1}] ends"
                raise ProfileError(f"{which}: gap {gap:.3g} mm (allowed {CONTINUITY_MM:g} mm)",
                                   field=f"segments[{i}].start" if i else "segments")
        for rail in RAIL_REGIONS:
            arcs = [i for i, s in enumerate(segments) if s.region == rail and s.kind == "arc"]
            if len(arcs) != 1:
                raise ProfileError(f"expected exactly one arc with region '{rail}', found {len(arcs)}",
                                   field="segments")
        check_contour(segments, bounds)  # before any sampling: a 1e6-scaled contour would take GBs
        profile = cls(name, segments, doc)
        if profile.area_mm2 <= MIN_CONTOUR_AREA_MM2:
            raise ProfileError(
                f"contour must run counter-clockwise (bore interior on the left); its signed area is "
                f"{profile.area_mm2:.6g} mm^2", field="segments")
        return profile

    def to_dict(self) -> dict[str, Any]:
        """The profile document as loaded (JSON-serialisable)."""
        return dict(self._source)

    # ------------------------------------------------------------------ derived geometry
    def _area(self) -> float:
        area = 0.0
        for s in self.segments:
            if s.kind == "line":
                area += 0.5 * (s.start[0] * s.end[1] - s.start[1] * s.end[0])
            else:
                area += _arc_area_term(s.centre, s.radius_mm, s.theta0_rad, s.theta0_rad + s.sweep_rad)
        return float(area)

    def _centroid(self) -> tuple[float, float]:
        pts = self.sample(spacing_mm=0.5)[0]
        return (float(pts[:, 0].mean()), float(pts[:, 1].mean()))

    def _end_normals(self, seg: Segment) -> tuple[np.ndarray, np.ndarray]:
        _, n = seg.point_at(np.array([0.0, seg.length_mm]))
        return n[0], n[1]

    def _pseudo_normals(self) -> np.ndarray:
        """Unit normal at each vertex i (start of segment i): mean of the adjacent normals."""
        out = np.zeros((len(self.segments), 2))
        for i, seg in enumerate(self.segments):
            n_prev_end = self._end_normals(self.segments[i - 1])[1]
            n_start = self._end_normals(seg)[0]
            v = n_prev_end + n_start
            norm = np.hypot(*v)
            out[i] = v / norm if norm > 1e-12 else n_start
        return out

    def _rail(self, region: str) -> RailGeometry:
        i = next(k for k, s in enumerate(self.segments) if s.region == region and s.kind == "arc")
        seg = self.segments[i]
        pts, n = seg.point_at(np.array([0.5 * seg.length_mm]))
        apex, normal = pts[0], n[0]
        tangent = np.array([-normal[1], normal[0]])  # travel direction: n is its right-hand normal
        concave = bool(seg.sweep_rad > 0)  # counter-clockwise about its centre: centre inside
        half_chord = seg.radius_mm * np.sin(min(abs(seg.sweep_rad) / 2, np.pi / 2))
        return RailGeometry(region, i, seg.centre, seg.radius_mm, (float(apex[0]), float(apex[1])),
                            (float(tangent[0]), float(tangent[1])), (float(normal[0]), float(normal[1])),
                            concave, float(half_chord))

    # ------------------------------------------------------------------ queries
    def region_of_segment(self, segment: np.ndarray) -> np.ndarray:
        """Region labels (object array) for segment indices."""
        return np.asarray(self.regions, dtype=object)[self.segment_region[np.asarray(segment)]]

    def segment_at(self, s_mm: np.ndarray) -> np.ndarray:
        """Index of the segment containing contour coordinate ``s_mm`` (wrapped into [0, perimeter))."""
        s = np.mod(np.asarray(s_mm, dtype=float), self.perimeter_mm)
        return np.clip(np.searchsorted(self.junctions_s_mm, s, side="right") - 1, 0, len(self.segments) - 1)

    def point_at(self, s_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Contour points and outward normals at contour coordinates ``s_mm`` (N,) -> (N, 2), (N, 2)."""
        s = np.mod(np.asarray(s_mm, dtype=float).ravel(), self.perimeter_mm)
        seg = self.segment_at(s)
        pts = np.empty((s.size, 2))
        nrm = np.empty((s.size, 2))
        for i, sg in enumerate(self.segments):
            m = seg == i
            if m.any():
                pts[m], nrm[m] = sg.point_at(s[m] - sg.s0_mm)
        return pts, nrm

    def sample(self, spacing_mm: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
        """Dense samples of the contour: points (N, 2) and their ``s_mm`` (N,)."""
        n = max(int(np.ceil(self.perimeter_mm / spacing_mm)), 8)
        s = (np.arange(n) + 0.5) * (self.perimeter_mm / n)
        return self.point_at(s)[0], s

    def distance_to_junction_mm(self, s_mm: np.ndarray) -> np.ndarray:
        """Distance along the contour from ``s_mm`` to the nearest segment junction."""
        s = np.mod(np.asarray(s_mm, dtype=float), self.perimeter_mm)[..., None]
        j = np.concatenate([self.junctions_s_mm, [self.perimeter_mm]])
        return np.abs(s - j).min(axis=-1)

    def closest(self, points: np.ndarray, engine: str = "numba") -> Closest:
        """Closest contour point for each of N points (shape (N, 2), mm).

        The signed deviation is ``(p - q) . n`` at a segment interior and ``|p - q|`` signed by the
        vertex pseudo-normal at a segment end, positive outside the contour. ``engine`` picks
        :meth:`closest_compiled` (parallel) or the NumPy reference :meth:`closest_reference`.
        """
        return by_engine(engine, self.closest_compiled, self.closest_reference)(points)

    def closest_compiled(self, points: np.ndarray) -> Closest:
        """:meth:`closest` by the compiled kernel (:func:`analytics._kernels.contour.closest_points`)."""
        p = np.ascontiguousarray(points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points must have shape (N, 2), got {p.shape}")
        q, s, d, seg, nrm = load("contour").closest_points(p, self.segment_table, self.perimeter_mm)
        return Closest(q, s, d, seg, nrm)

    def closest_reference(self, points: np.ndarray) -> Closest:
        """NumPy reference of :meth:`closest` (vectorised over points, a loop over segments)."""
        p = np.asarray(points, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"points must have shape (N, 2), got {p.shape}")
        n = p.shape[0]
        best_d2 = np.full(n, np.inf)
        best_q = np.zeros((n, 2))
        best_s = np.zeros(n)
        best_seg = np.zeros(n, dtype=np.int64)
        best_n = np.zeros((n, 2))
        best_vertex = np.zeros(n, dtype=bool)
        nseg = len(self.segments)
        for i, sg in enumerate(self.segments):
            q, u, nrm, at_vertex, vertex_idx = self._closest_on_segment(sg, p)
            d2 = np.sum((p - q) ** 2, axis=1)
            better = d2 < best_d2
            if not better.any():
                continue
            best_d2[better] = d2[better]
            best_q[better] = q[better]
            best_s[better] = sg.s0_mm + u[better]
            best_seg[better] = i
            vn = self._vertex_normals[vertex_idx % nseg]
            best_n[better] = np.where(at_vertex[better, None], vn[better], nrm[better])
            best_vertex[better] = at_vertex[better]
        diff = p - best_q
        proj = np.sum(diff * best_n, axis=1)
        dist = np.sqrt(best_d2)
        signed = np.where(best_vertex, np.copysign(dist, proj), proj)
        return Closest(best_q, np.mod(best_s, self.perimeter_mm), signed, best_seg, best_n)

    def _closest_on_segment(self, sg: Segment, p: np.ndarray):
        """Closest points on one segment: q (N,2), local arc length u (N,), interior normal (N,2),
        whether q is an end point (N,), and which vertex index (start = i, end = i + 1)."""
        i = self.segments.index(sg)
        if sg.kind == "line":
            a = np.asarray(sg.start)
            d = (np.asarray(sg.end) - a) / sg.length_mm
            t = (p - a) @ d
            u = np.clip(t, 0.0, sg.length_mm)
            q = a + u[:, None] * d
            nrm = np.broadcast_to(np.array([d[1], -d[0]]), p.shape)
            at_start, at_end = t <= 0.0, t >= sg.length_mm
        else:
            c = np.asarray(sg.centre)
            r = sg.radius_mm
            dv = p - c
            phi = np.arctan2(dv[:, 1], dv[:, 0])
            sgn = 1.0 if sg.sweep_rad > 0 else -1.0
            rel = np.mod(sgn * (phi - sg.theta0_rad), TWO_PI)
            span = abs(sg.sweep_rad)
            inside = rel <= span
            radial = np.stack([np.cos(phi), np.sin(phi)], axis=1)
            q_arc = c + r * radial
            a, b = np.asarray(sg.start), np.asarray(sg.end)
            da = np.sum((p - a) ** 2, axis=1)
            db = np.sum((p - b) ** 2, axis=1)
            to_start = ~inside & (da <= db)
            to_end = ~inside & ~to_start
            q = np.where(to_start[:, None], a, np.where(to_end[:, None], b, q_arc))
            u = np.where(to_start, 0.0, np.where(to_end, sg.length_mm, r * rel))
            nrm = sgn * radial
            at_start, at_end = to_start, to_end
        at_vertex = at_start | at_end
        vertex_idx = np.where(at_end, i + 1, i)
        return q, u, nrm, at_vertex, vertex_idx
