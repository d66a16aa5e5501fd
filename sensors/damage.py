"""A family of bore damage: named, parameterised shapes that combine freely (issue 18 item 1).

Each shape is a frozen dataclass whose :meth:`Damage.deviation_mm` gives the true surface deviation
(mm, positive outside the design contour: material lost; negative inside: material added) at contour
coordinate ``s`` and axial ``z`` after ``shots`` shots. Every shape is zero at 0 shots and grows with
shots. A :class:`DamagedBore` sums a tuple of them and plugs into the simulator wherever a
:class:`sensors.simulator.LauncherModel` goes (``simulate_run``, ``save_run``, ``SimulatedRun.truth_grid_um``):
same ``deviation_mm(s, z, shots, extra_pits, foreign_body)`` and ``centre_line_mm(z, shots)``.

Why these shapes. The method's paper (its Fig. 9) finds rail depressions concentrated at the middle
of the rails along x, and insulator depressions concentrated on both sides along y, **next to the
rails**: aluminium splash from the melting armature. Railgun studies add current crowding at rail
edges and corners, tear-drop gouges, an armature leaning to one side (the two rails wear unequally),
and aluminium transfer layers on the rails (deposits, inward). The simulator's own model (cos^2 rail
wear, 1 - u^2 ablation bands, insulator deposits 6 mm from the rails, pits) is one member:
:func:`legacy_damage`.

Coordinates. On a rail, ``u`` runs from -1 at the rail arc's start to +1 at its end (arc length);
``toward_x`` is +1 where u grows with x. Off the rails, ``junction_mm`` is the distance along the
contour to the nearest rail end (the rail-insulator junction, or the rail end of a fillet).
"""
from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from analytics.profile import RAIL_REGIONS, BoreProfile

from .damage_base import Axial, Damage, Locus, across_profile, locate
from .simulator import ForeignBody, Pit, bow_centre_line_mm

__all__ = ["Axial", "Locus", "Damage", "RailWear", "LeaningArmature", "JunctionDamage", "InsulatorDeposit",
           "RailDeposits", "Gouges", "AblationBands", "Pits", "DamagedBore", "legacy_damage", "locate"]


@dataclass(frozen=True)
class RailWear(Damage):
    """Rail wear (material loss), ``rate_um_per_shot`` (upper, lower rail) at its strongest.

    ``across`` is its shape across the rail: ``centre`` (cos^2, zero at the edges: the simulator's;
    the paper's Fig. 9 finds rail depressions concentrated at the middle along x, where the armature
    presses hardest), ``narrow`` (cos^8: a contact band half as wide), ``wide`` (1 - u^4: the contact
    covers nearly the whole rail), ``edges`` (30 % across the rail rising to 100 % at the edges:
    current crowding, the current concentrating at the rail edges and corners), ``even`` (the same
    across the whole width, reaching the junctions: an old bore). Unequal rates are unequal rails;
    ``lean`` in [-1, 1] tilts the wear across each rail toward +x (``lean`` > 0) or -x: an armature
    leaning to one side presses that side harder."""

    rate_um_per_shot: tuple[float, float] = (0.15, 0.13)
    across: str = "centre"
    lean: float = 0.0
    axial: Axial = Axial("breech")

    def deviation_mm(self, loc, z, shots, bore_length_mm):
        rate = np.where(loc.rail == 0, self.rate_um_per_shot[0], self.rate_um_per_shot[1])
        shape = across_profile(self.across, loc.u) * np.clip(1.0 + self.lean * loc.u * loc.toward_x, 0.0, None)
        return np.where(loc.rail >= 0, 1e-3 * rate * shots * shape * self.axial.factor(z, bore_length_mm), 0.0)


@dataclass(frozen=True)
class LeaningArmature(RailWear):
    """One-sided rail wear: an armature leaning to one side rides on one rail and on one side of it
    (railgun studies: unequal rail wear from armature lean and in-bore balloting), so one rail wears
    far more than the other and across it toward the leaning side."""

    rate_um_per_shot: tuple[float, float] = (0.20, 0.04)
    across: str = "wide"
    lean: float = 0.8
    axial: Axial = Axial("flat")


def patches(z: np.ndarray, wavelength_mm: float, phase: float, patchiness: float) -> np.ndarray:
    """A factor in [1 - patchiness, 1] varying along z: splash and transfer layers are patchy."""
    return 1.0 - patchiness * 0.5 * (1.0 + np.sin(2 * np.pi * z / wavelength_mm + phase))


@dataclass(frozen=True)
class JunctionDamage(Damage):
    """Insulator erosion and aluminium deposits right at the rail-insulator junctions.

    The paper's Fig. 9: insulator depressions concentrate on both sides along y, next to the rails,
    from the aluminium splash of the melting armature; the arc at the armature's trailing edge erodes
    the insulator where it meets the rail (``erosion_um_per_shot``, decaying as exp(-d /
    ``erosion_mm``) with the distance d from the junction), and the splash that freezes there builds a
    deposit (``deposit_um_per_shot`` inward, Gaussian at ``deposit_offset_mm`` of width
    ``deposit_sigma_mm``). Both are patchy along z. ``rails`` selects the junctions of which rails."""

    erosion_um_per_shot: float = 0.06
    erosion_mm: float = 1.5
    deposit_um_per_shot: float = 0.03
    deposit_offset_mm: float = 2.5
    deposit_sigma_mm: float = 1.0
    rails: tuple[int, ...] = (0, 1)
    patch_wavelength_mm: float = 350.0
    patchiness: float = 0.5
    phase: float | None = None
    axial: Axial = Axial("flat")

    def realise(self, rng, profile, bore_length_mm):
        return self if self.phase is not None else replace(self, phase=float(rng.uniform(0, 2 * np.pi)))

    def deviation_mm(self, loc, z, shots, bore_length_mm):
        d = loc.junction_mm
        near = (loc.rail < 0) & np.isin(loc.junction_rail, self.rails)
        shape = (self.erosion_um_per_shot * np.exp(-d / self.erosion_mm)
                 - self.deposit_um_per_shot * np.exp(-0.5 * ((d - self.deposit_offset_mm) / self.deposit_sigma_mm) ** 2))
        along = patches(z, self.patch_wavelength_mm, self.phase or 0.0, self.patchiness)
        return np.where(near, 1e-3 * shots * shape * along * self.axial.factor(z, bore_length_mm), 0.0)


@dataclass(frozen=True)
class InsulatorDeposit(Damage):
    """Aluminium deposits on the insulators (inward), Gaussian at ``offset_mm`` from the nearest rail:
    the simulator's model (6 mm, 2 mm wide, varying by 30 % along z with a 900 mm period): armature
    material sprayed across the bore condenses on the cooler insulator faces."""

    rate_um_per_shot: float = 0.04
    offset_mm: float = 6.0
    sigma_mm: float = 2.0
    along_amplitude: float = 0.3
    along_wavelength_mm: float = 900.0
    axial: Axial = Axial("flat")

    def deviation_mm(self, loc, z, shots, bore_length_mm):
        bump = np.exp(-0.5 * ((loc.junction_mm - self.offset_mm) / self.sigma_mm) ** 2)
        along = 1.0 + self.along_amplitude * np.sin(2 * np.pi * z / self.along_wavelength_mm)
        return -np.where(loc.rail >= 0, 0.0, 1e-3 * self.rate_um_per_shot * shots * bump * along
                         * self.axial.factor(z, bore_length_mm))


@dataclass(frozen=True)
class RailDeposits(Damage):
    """Aluminium transfer layers on the rails (inward, negative deviation): the armature's aluminium
    smeared onto the rail surface where it melts, in patches along the bore, across the contact
    width (Gaussian in u about ``centre_u`` of width ``sigma_u``); ``rails`` on which rails."""

    rate_um_per_shot: float = 0.03
    centre_u: float = 0.0
    sigma_u: float = 0.6
    rails: tuple[int, ...] = (0, 1)
    patch_wavelength_mm: float = 500.0
    patchiness: float = 0.8
    phases: tuple[float, ...] = ()
    axial: Axial = Axial("flat")

    def realise(self, rng, profile, bore_length_mm):
        return self if self.phases else replace(self, phases=tuple(float(p) for p in rng.uniform(0, 2 * np.pi, 2)))

    def deviation_mm(self, loc, z, shots, bore_length_mm):
        ph = self.phases or (0.0, 0.0)
        phase = np.where(loc.rail == 0, ph[0], ph[1])
        along = patches(z, self.patch_wavelength_mm, phase, self.patchiness)
        shape = np.exp(-0.5 * ((loc.u - self.centre_u) / self.sigma_u) ** 2)
        on = (loc.rail >= 0) & np.isin(loc.rail, self.rails)
        return -np.where(on, 1e-3 * self.rate_um_per_shot * shots * shape * along
                         * self.axial.factor(z, bore_length_mm), 0.0)


@dataclass(frozen=True)
class Gouges(Damage):
    """Tear-drop gouges on the rails (material loss): hypervelocity sliding contact melts and tears
    out a crater with a steep head and a tail that tapers along the armature's travel (+z). A gouge
    is (s_mm, z_mm of its head, length_mm, half_width_mm, depth_mm, born_shot); its depth grows from
    its ``born_shot`` over ``mature_shots``. ``sites`` empty: ``n`` sites drawn on the rails."""

    n: int = 4
    sites: tuple[tuple[float, float, float, float, float, int], ...] = ()
    mature_shots: int = 800
    depth_mm: tuple[float, float] = (0.05, 0.25)

    def realise(self, rng, profile, bore_length_mm):
        if self.sites:
            return self
        out = []
        for _ in range(self.n):
            seg = profile.segments[profile.rails[RAIL_REGIONS[rng.integers(2)]].segment]
            out.append((float(seg.s0_mm + seg.length_mm * rng.uniform(0.15, 0.85)),
                        float(rng.uniform(0.05, 0.9) * bore_length_mm), float(rng.uniform(20, 60)),
                        float(rng.uniform(1.0, 3.0)), float(rng.uniform(*self.depth_mm)), int(rng.integers(0, 1500))))
        return replace(self, sites=tuple(out))

    def deviation_mm(self, loc, z, shots, bore_length_mm):
        dev = np.zeros(np.shape(z))
        for s0, z0, length, half, depth, born in self.sites:
            grown = depth * float(np.clip((shots - born) / self.mature_shots, 0.0, 1.0))
            if grown <= 0:
                continue
            t = np.clip((z - z0) / length, 0.0, 1.0)
            along = np.where((z >= z0) & (z <= z0 + length), 6.75 * t * (1 - t) ** 2, 0.0)  # max 1 at t = 1/3
            width = half * np.sqrt(np.maximum(along, 1e-6))
            dev += np.where(loc.rail >= 0, grown * along * np.exp(-0.5 * ((loc.s_mm - s0) / width) ** 2), 0.0)
        return dev


@dataclass(frozen=True)
class AblationBands(Damage):
    """Ablation bands across the rails at fixed axial positions (z_mm, sigma_z_mm, um_per_shot): where
    the armature's contact transitions (a start-up arc, a velocity skip) it arcs and ablates a band
    across the rails. ``across``: ``parabola`` (1 - u^2, the simulator's) or ``even`` (the whole width).
    ``bands`` empty: ``n`` bands drawn."""

    bands: tuple[tuple[float, float, float], ...] = ()
    n: int = 3
    across: str = "parabola"

    def realise(self, rng, profile, bore_length_mm):
        if self.bands:
            return self
        return replace(self, bands=tuple((float(rng.uniform(0.05, 0.95) * bore_length_mm), float(rng.uniform(10, 30)),
                                          float(rng.uniform(0.02, 0.06))) for _ in range(self.n)))

    def deviation_mm(self, loc, z, shots, bore_length_mm):
        dev = np.zeros(np.shape(z))
        shape = across_profile(self.across, loc.u)
        for zb, sig, r in self.bands:
            dev += np.where(loc.rail >= 0, 1e-3 * r * shots * np.exp(-0.5 * ((z - zb) / sig) ** 2) * shape, 0.0)
        return dev


@dataclass(frozen=True)
class Pits(Damage):
    """Local pits (the simulator's :class:`~sensors.simulator.Pit`): arc spots that appear at a shot
    and deepen to their depth. ``pits`` empty: ``n`` drawn on the rails as ``LauncherModel.build`` does."""

    pits: tuple[Pit, ...] = ()
    n: int = 6

    def realise(self, rng, profile, bore_length_mm):
        if self.pits:
            return self
        rails = [profile.segments[profile.rails[r].segment] for r in RAIL_REGIONS]
        out = []
        for _ in range(self.n):
            seg = rails[rng.integers(2)]
            out.append(Pit(float(seg.s0_mm + seg.length_mm * rng.uniform(0.2, 0.8)),
                           float(rng.uniform(0.1, 0.9) * bore_length_mm), float(rng.uniform(0.05, 0.2)),
                           born_shot=int(rng.integers(0, 1500))))
        return replace(self, pits=tuple(out))

    def deviation_mm(self, loc, z, shots, bore_length_mm):
        return _pits_mm(self.pits, loc.s_mm, z, shots, loc.perimeter_mm)


def _pits_mm(pits, s, z, shots, per) -> np.ndarray:
    dev = np.zeros(np.shape(z))
    for pit in pits:
        depth = pit.depth_at(shots)
        if depth <= 0:
            continue
        ds = np.mod(s - pit.s_mm + 0.5 * per, per) - 0.5 * per
        dev += depth * np.exp(-0.5 * ((ds / pit.sigma_s_mm) ** 2 + ((z - pit.z_mm) / pit.sigma_z_mm) ** 2))
    return dev


def legacy_damage(model) -> tuple[Damage, ...]:
    """The shapes of a :class:`sensors.simulator.LauncherModel` (no maintenance): the simulator's
    damage model as one member of the family."""
    if model.maintenance_shots:
        raise ValueError("legacy_damage: a launcher with maintenance shots has no single damage tuple")
    return (RailWear(tuple(model.rail_wear_um_per_shot), "centre", 0.0,
                     Axial("breech", model.muzzle_wear_fraction, model.wear_decay_mm)),
            AblationBands(tuple(model.ablation_bands), 0, "parabola"),
            InsulatorDeposit(model.deposit_um_per_shot, model.deposit_offset_mm, model.deposit_sigma_mm),
            Pits(tuple(model.pits), 0))


@dataclass(frozen=True)
class DamagedBore:
    """A launcher's bore with a combination of damage shapes, as the simulator takes it (duck-typed
    for :class:`sensors.simulator.LauncherModel`: ``profile``, ``launcher_id``, ``deviation_mm``,
    ``centre_line_mm``, ``describe``). Build with :meth:`build` (draws the shapes' random features
    and the bows from ``seed`` and the launcher id, as ``LauncherModel.build`` does)."""

    launcher_id: str
    profile: BoreProfile
    damage: tuple[Damage, ...] = ()
    bore_length_mm: float = 6000.0
    bow_side_mm: float = 0.35
    bow_arch_mm: float = -0.25
    bow_growth_per_kshot: float = 0.05
    maintenance_shots: tuple[int, ...] = field(default=())

    @classmethod
    def build(cls, launcher_id: str, profile: BoreProfile, damage, seed: int = 0,
              bore_length_mm: float = 6000.0, **overrides) -> "DamagedBore":
        rng = np.random.default_rng([seed, zlib.crc32(launcher_id.encode()), 18])
        shapes = tuple(d.realise(rng, profile, bore_length_mm) for d in damage)
        params = dict(bow_side_mm=float(rng.uniform(0.2, 0.5) * rng.choice([-1, 1])),
                      bow_arch_mm=float(rng.uniform(0.15, 0.4) * rng.choice([-1, 1])))
        params.update(overrides)
        return cls(launcher_id, profile, shapes, bore_length_mm, **params)

    @classmethod
    def from_launcher(cls, model) -> "DamagedBore":
        """The simulator's ``LauncherModel`` as a damaged bore (same surface, same centre line)."""
        return cls(model.launcher_id, model.profile, legacy_damage(model), model.bore_length_mm,
                   model.bow_side_mm, model.bow_arch_mm, model.bow_growth_per_kshot)

    def deviation_mm(self, s_mm, z_mm, shots: float, extra_pits: tuple[Pit, ...] = (),
                     foreign_body: ForeignBody | None = None) -> np.ndarray:
        """True surface deviation (mm, positive outside the design contour) at (s, z) after ``shots``."""
        s, z = np.broadcast_arrays(np.mod(np.asarray(s_mm, float), self.profile.perimeter_mm), np.asarray(z_mm, float))
        loc = locate(self.profile, s)
        dev = np.zeros(s.shape)
        for d in self.damage:
            dev += d.deviation_mm(loc, z, shots, self.bore_length_mm)
        dev += _pits_mm(tuple(extra_pits), loc.s_mm, z, shots, loc.perimeter_mm)
        if foreign_body is not None:
            dev = np.where(foreign_body.covers(s, z), -foreign_body.height_mm, dev)
        return dev

    def centre_line_mm(self, z_mm, shots: float) -> tuple[np.ndarray, np.ndarray]:
        return bow_centre_line_mm(z_mm, shots, self.bore_length_mm, self.bow_side_mm, self.bow_arch_mm,
                                  self.bow_growth_per_kshot)

    def describe(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k not in ("profile", "damage")}
        d["profile_name"] = self.profile.name
        d["damage"] = [{"type": type(x).__name__, **asdict(x)} for x in self.damage]
        return d
