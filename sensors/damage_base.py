"""The coordinates and the axial profiles the damage shapes of :mod:`sensors.damage` are built on."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from analytics.profile import RAIL_REGIONS, BoreProfile

__all__ = ["Locus", "locate", "Axial", "Damage", "across_profile"]


@dataclass(frozen=True)
class Locus:
    """Where contour points lie: rail index (0 upper, 1 lower, -1 off the rails), ``u`` in [-1, 1]
    across the rail, ``toward_x`` (+1/-1 per point's rail) and, off the rails, ``junction_mm`` (distance
    along the contour to the nearest rail end; 0 on the rails) and ``junction_rail`` (that end's rail)."""

    s_mm: np.ndarray
    rail: np.ndarray
    u: np.ndarray
    toward_x: np.ndarray
    junction_mm: np.ndarray
    junction_rail: np.ndarray
    perimeter_mm: float


def locate(profile: BoreProfile, s_mm) -> Locus:
    """The :class:`Locus` of contour coordinates ``s_mm`` (any shape; wrapped into the perimeter)."""
    per = profile.perimeter_mm
    s = np.mod(np.asarray(s_mm, float), per)
    rail = np.full(s.shape, -1)
    u = np.zeros(s.shape)
    toward = np.ones(s.shape)
    ends, end_rail = [], []
    for k, name in enumerate(RAIL_REGIONS):
        seg = profile.segments[profile.rails[name].segment]
        m = (s >= seg.s0_mm) & (s < seg.s1_mm)
        rail[m] = k
        u[m] = 2.0 * (s[m] - seg.s0_mm) / seg.length_mm - 1.0
        toward[m] = 1.0 if seg.end[0] >= seg.start[0] else -1.0
        ends += [seg.s0_mm, seg.s1_mm]
        end_rail += [k, k]
    d = np.abs(s[..., None] - np.asarray(ends))
    d = np.minimum(d, per - d)
    nearest = d.argmin(axis=-1)
    junction = np.where(rail >= 0, 0.0, d.min(axis=-1))
    return Locus(s, rail, u, toward, junction, np.asarray(end_rail)[nearest], per)


@dataclass(frozen=True)
class Axial:
    """How a shape's strength varies along the bore, a factor of z (at most 1).

    ``flat``: 1 everywhere. ``breech``: ``floor + (1 - floor) exp(-z / decay_mm)`` (the simulator's:
    the armature is hottest and the current highest at the breech, where it starts from rest and the
    contact is freshest). ``muzzle``: ``floor + (1 - floor) z / L``, growing toward the muzzle (the
    armature's speed and its arcing as the contact wears grow along the bore). ``peak``: ``floor +
    (1 - floor) exp(-((z / L - peak_at) / width)^2 / 2)``, peaking partway (transition from
    solid to arcing contact partway along). ``L`` is the bore's length."""

    kind: str = "flat"
    floor: float = 0.45
    decay_mm: float = 2000.0
    peak_at: float = 0.5
    width: float = 0.2

    def __post_init__(self):
        if self.kind not in ("flat", "breech", "muzzle", "peak"):
            raise ValueError(f"expected flat, breech, muzzle or peak, got {self.kind!r}")

    def factor(self, z_mm: np.ndarray, bore_length_mm: float) -> np.ndarray:
        z = np.asarray(z_mm, float)
        f = self.floor
        if self.kind == "flat":
            return np.ones(z.shape)
        if self.kind == "breech":
            return f + (1 - f) * np.exp(-z / self.decay_mm)
        x = np.clip(z / bore_length_mm, 0.0, 1.0)
        if self.kind == "muzzle":
            return f + (1 - f) * x
        return f + (1 - f) * np.exp(-0.5 * ((x - self.peak_at) / self.width) ** 2)


class Damage:
    """A damage shape. ``deviation_mm(loc, z, shots, bore_length_mm)``: deviation (mm) at the points of
    ``loc`` (a :class:`Locus`) and axial ``z`` (same shape) after ``shots``; zero at 0 shots.
    ``realise(rng, profile, bore_length_mm)`` draws the shape's random features (sites, phases) left
    unset, so that the realised shape says exactly what the bore has (it is written to
    ``truth/model.json``)."""

    def deviation_mm(self, loc: Locus, z: np.ndarray, shots: float, bore_length_mm: float) -> np.ndarray:
        raise NotImplementedError

    def realise(self, rng: np.random.Generator, profile: BoreProfile, bore_length_mm: float) -> "Damage":
        return self


def across_profile(kind: str, u: np.ndarray) -> np.ndarray:
    if kind == "centre":
        return np.cos(0.5 * np.pi * u) ** 2
    if kind == "narrow":
        return np.cos(0.5 * np.pi * u) ** 8
    if kind == "wide":
        return 1.0 - u ** 4
    if kind == "edges":
        return 0.3 + 0.7 * np.exp(-(1.0 - np.abs(u)) / 0.12)
    if kind == "even":
        return np.ones(u.shape)
    if kind == "parabola":
        return 1.0 - u * u
    raise ValueError(f"expected centre, narrow, wide, edges, even or parabola, got {kind!r}")
