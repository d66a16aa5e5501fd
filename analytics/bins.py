"""Contour bins laid per segment: no bin spans a junction between two segments.

Each segment of the design contour (a rail arc, an insulator line, a fillet) is cut into bins of
``bin_mm`` from its start; the remainder ``r`` at its end becomes a shorter last bin when
``r >= bin_mm / 2``, else it is merged into the previous bin (which is then ``bin_mm + r`` wide); a
segment shorter than half a bin is one bin. So a cell never holds points of two surfaces: the old
bins ``[k * bin_mm, (k + 1) * bin_mm)`` from the contour start straddled three of the four
rail/insulator junctions of the standard profile, and their median flipped between the two surfaces
(spread 19-39 um against 4 um beside them: 45 of 49 false findings of issue 12's campaign), and the
last one was a 0.3 mm sliver of 2-4 points.

A point's bin is found from its closest segment and its arc length ``u`` from that segment's start:
``first_bin[segment] + min(int(u / bin_mm), n_bins[segment] - 1)`` (the kernel and the NumPy
reference use this same rule). A bin's ``s_mm`` is its centre; its region and segment are its
segment's. Bins next to a junction (the first and last bin of each segment) are marked
``at_junction``: there the surface turns a corner, and they never make a finding alone.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .profile import BoreProfile

__all__ = ["ContourBins", "segment_bin_counts"]


def segment_bin_counts(length_mm: np.ndarray, bin_mm: float) -> np.ndarray:
    """Number of bins of each segment (S,) under the rule of the module docstring."""
    length = np.asarray(length_mm, float)
    full = np.floor(length / bin_mm + 1e-9).astype(np.int64)
    rest = length - full * bin_mm
    return np.maximum(full + (rest >= 0.5 * bin_mm - 1e-9), 1)


@dataclass(frozen=True)
class ContourBins:
    """Bins along the contour, B of them, in contour order.

    ``centres_mm``, ``lo_mm``, ``hi_mm`` (B,) centre and edges (contour coordinate ``s_mm``);
    ``segment`` (B,) the design segment of each bin; ``region`` (B,) index into ``regions``;
    ``junction_distance_mm`` (B,) from the centre to the nearest junction; ``at_junction`` (B,) the
    first or last bin of its segment; ``point_mm``, ``normal`` (B, 2) the design point and outward
    normal at the centre; ``first_bin``, ``n_bins_of_segment`` (S,) int64 (the kernel's table)."""

    bin_mm: float
    centres_mm: np.ndarray
    region: np.ndarray
    regions: tuple[str, ...]
    junction_distance_mm: np.ndarray
    lo_mm: np.ndarray
    hi_mm: np.ndarray
    segment: np.ndarray
    at_junction: np.ndarray
    point_mm: np.ndarray
    normal: np.ndarray
    first_bin: np.ndarray
    n_bins_of_segment: np.ndarray
    segment_s0_mm: np.ndarray
    perimeter_mm: float

    @property
    def n_bins(self) -> int:
        return int(self.centres_mm.size)

    @property
    def width_mm(self) -> np.ndarray:
        """Width of each bin (B,)."""
        return self.hi_mm - self.lo_mm

    @classmethod
    def for_profile(cls, profile: BoreProfile, bin_mm: float = 1.0) -> "ContourBins":
        bin_mm = float(bin_mm)
        length = np.array([s.length_mm for s in profile.segments])
        s0 = np.array([s.s0_mm for s in profile.segments])
        counts = segment_bin_counts(length, bin_mm)
        first = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        seg = np.repeat(np.arange(length.size), counts)
        k = np.arange(seg.size) - first[seg]
        lo = s0[seg] + k * bin_mm
        hi = np.where(k == counts[seg] - 1, s0[seg] + length[seg], lo + bin_mm)
        centres = 0.5 * (lo + hi)
        point, normal = profile.point_at(centres)
        at_junction = (k == 0) | (k == counts[seg] - 1)
        return cls(bin_mm, centres, profile.segment_region[seg], profile.regions,
                   profile.distance_to_junction_mm(centres), lo, hi, seg.astype(np.int64), at_junction,
                   point, normal, first, counts.astype(np.int64), s0, float(profile.perimeter_mm))

    def index(self, segment: np.ndarray, s_mm: np.ndarray) -> np.ndarray:
        """Bin of points on ``segment`` (N,) at contour coordinate ``s_mm`` (N,) (wrapped or not)."""
        seg = np.asarray(segment, np.int64)
        u = np.mod(np.asarray(s_mm, float) - self.segment_s0_mm[seg], self.perimeter_mm)
        u = np.where(u > 0.5 * self.perimeter_mm, 0.0, u)  # just before the segment start: its first bin
        k = np.minimum((u / self.bin_mm).astype(np.int64), self.n_bins_of_segment[seg] - 1)
        return self.first_bin[seg] + k

    def index_of_s(self, s_mm: np.ndarray) -> np.ndarray:
        """Bin containing contour coordinate ``s_mm`` (by the bin edges)."""
        s = np.mod(np.asarray(s_mm, float), self.perimeter_mm)
        return np.clip(np.searchsorted(self.lo_mm, s, side="right") - 1, 0, self.n_bins - 1)
