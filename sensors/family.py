"""The damage family and its held-out split (issue 18 items 1-2): bore designs, members, seeds.

A member is (name, design, damage combination, scan settings[, a 5 mm foreign body]); a run of it is
simulated by :func:`simulate_member` through the simulator's own path (``simulate_run``; ``save_run``
writes ``bore-run/1`` plus the truth).

**The split was fixed in code before any tuning, and must never be used to tune.** ``TUNING``
members with ``TUNING_SEEDS`` are for choosing and tuning a method (a default is chosen by its worst
case there); ``HELD_OUT`` members with ``HELD_OUT_SEEDS`` are run once, at the end, to quote what the
method does on bores it was not tuned on. The held-out members differ from the tuning ones in their
damage combinations, and two of their designs (``concave-R70-w54-f1``, ``convex-R100-w46``) appear
in no tuning member. Changing a member, a seed, or moving one across the split, after figures have
been taken on it, invalidates those figures (``tests/test_damage_family.py`` pins the names and
seeds). The foreign body is not wear: it is stuck in the bore whatever the shot count.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from analytics.profile import RAIL_REGIONS, BoreProfile

from .damage import (AblationBands, Axial, DamagedBore, Gouges, InsulatorDeposit, JunctionDamage, LeaningArmature,
                     Pits, RailDeposits, RailWear)
from .profiles import rail_insulator_profile
from .runformat import default_profile_path, load_profile
from .simulator import LauncherModel, ScanConfig, SimulatedRun, default_foreign_body, simulate_run

__all__ = ["DESIGNS", "Member", "TUNING", "HELD_OUT", "TUNING_SEEDS", "HELD_OUT_SEEDS", "MEMBERS", "SPLITS",
           "design_profile", "member_bore", "member_scan", "simulate_member", "has_unworn_reference", "split_of",
           "true_bore_size_mm"]

#: design name -> keyword arguments of ``sensors.profiles.rail_insulator_profile`` (None: the default file)
DESIGNS: dict[str, dict | None] = {
    "concave-R60-w50": None,
    "concave-R45-w40": dict(width_mm=40.0, rail_radius_mm=45.0, apex_height_mm=34.0),
    "concave-R80-w56-f1.5": dict(width_mm=56.0, rail_radius_mm=80.0, apex_height_mm=42.0, fillet_mm=1.5),
    "convex-R80-w44-f1.5": dict(width_mm=44.0, rail_radius_mm=80.0, apex_height_mm=36.0, convex=True, fillet_mm=1.5),
    "convex-R120-w50": dict(width_mm=50.0, rail_radius_mm=120.0, apex_height_mm=40.0, convex=True),
    # held-out only
    "concave-R70-w54-f1": dict(width_mm=54.0, rail_radius_mm=70.0, apex_height_mm=40.0, fillet_mm=1.0),
    "convex-R100-w46": dict(width_mm=46.0, rail_radius_mm=100.0, apex_height_mm=38.0, convex=True),
}


@lru_cache(maxsize=None)
def design_profile(name: str) -> BoreProfile:
    """The design profile of a family design."""
    kw = DESIGNS[name]
    if kw is None:
        return load_profile(default_profile_path())
    return BoreProfile.from_dict(rail_insulator_profile(name, **kw))


@dataclass(frozen=True)
class Member:
    """A member of the family. ``damage`` None: the simulator's own model (``LauncherModel.build``,
    drawn from the seed). ``scan``: ``ScanConfig`` settings as (name, value) pairs."""

    name: str
    design: str
    damage: tuple | None
    scan: tuple[tuple[str, float | None], ...] = ()
    foreign_body: bool = False
    note: str = ""

    @property
    def launcher_id(self) -> str:
        return f"F-{self.name}"


def _scan(noise=10.0, occlusion=7.0, roll=4.0, centre=None):
    return (("point_noise_um", noise), ("occlusion_deg", occlusion), ("max_roll_deg", roll),
            ("occlusion_centre_deg", centre))


UPPER, LOWER = 90.0, -90.0  # occluded sector on the upper / lower rail

TUNING: tuple[Member, ...] = (
    Member("sim-model", "concave-R60-w50", None, _scan(), note="the simulator's model (LauncherModel.build)"),
    Member("sim-model-fb", "concave-R60-w50", None, _scan(), True, "the simulator's model + a 5 mm foreign body"),
    Member("narrow-unequal-R45", "concave-R45-w40",
           (RailWear((0.16, 0.09), "narrow"), InsulatorDeposit(), Pits()), _scan(9.0, 7.0, 3.5, UPPER),
           note="narrow centre wear, unequal rails, occlusion on the upper rail"),
    Member("wide-gouged-convex-R80", "convex-R80-w44-f1.5",
           (RailWear((0.12, 0.12), "wide", axial=Axial("muzzle")), Gouges(5)), _scan(8.0, 6.0, 4.0, LOWER),
           note="wide centre wear growing toward the muzzle, tear-drop gouges"),
    Member("crowding-bands-R60", "concave-R60-w50",
           (RailWear((0.10, 0.08), "edges", axial=Axial("peak", peak_at=0.5)), AblationBands()),
           _scan(10.0, 7.0, 4.0, LOWER), note="current crowding at the rail edges, peaking partway; ablation bands"),
    Member("lean-R80", "concave-R80-w56-f1.5", (LeaningArmature(), RailWear((0.03, 0.03), "centre")),
           _scan(9.0, 8.0, 3.0, UPPER), note="armature lean: one rail, one side"),
    Member("junction-R60", "concave-R60-w50", (RailWear((0.14, 0.12), "centre"), JunctionDamage()),
           _scan(10.0, 7.0, 4.0), note="centre wear + insulator erosion and Al deposits at the junctions"),
    Member("rail-deposits-convex-R120", "convex-R120-w50",
           (RailWear((0.12, 0.10), "centre"), RailDeposits(), InsulatorDeposit()), _scan(9.0, 7.0, 3.5, UPPER),
           note="Al transfer layers on the rails"),
    Member("even-muzzle-R45", "concave-R45-w40", (RailWear((0.12, 0.10), "even", axial=Axial("muzzle")), Pits()),
           _scan(10.0, 6.0, 4.0), note="wear across the whole rail width, growing toward the muzzle"),
    Member("peak-junction-convex-R80", "convex-R80-w44-f1.5",
           (RailWear((0.15, 0.11), "centre", axial=Axial("peak", peak_at=0.4)), AblationBands(),
            JunctionDamage(0.05, deposit_um_per_shot=0.0)), _scan(10.0, 7.0, 4.0, LOWER),
           note="centre wear peaking partway, ablation bands, junction erosion"),
    Member("fb-convex-R120", "convex-R120-w50", (RailWear((0.10, 0.09), "centre"), InsulatorDeposit()),
           _scan(8.0, 7.0, 3.0), True, "convex with a 5 mm foreign body"),
    Member("old-even-R80", "concave-R80-w56-f1.5", (RailWear((0.09, 0.13), "even"), JunctionDamage()),
           _scan(9.0, 7.0, 4.0, LOWER), note="an old bore: even wear + junction erosion and deposits"),
)

HELD_OUT: tuple[Member, ...] = (
    Member("old-bore", "concave-R60-w50",
           (RailWear((0.15, 0.11), "even"), JunctionDamage(0.08, deposit_um_per_shot=0.03), Gouges(3),
            AblationBands(across="even")), _scan(10.0, 8.0, 4.0),
           note="rails worn across their whole width, junction erosion, gouges"),
    Member("convex-even-deposits", "convex-R80-w44-f1.5",
           (RailWear((0.12, 0.12), "even", axial=Axial("flat")), RailDeposits(0.04),
            JunctionDamage(0.06, deposit_um_per_shot=0.0)), _scan(9.0, 7.0, 4.0, UPPER),
           note="convex, even wear reaching the junctions, Al deposits on the rails, insulator erosion"),
    Member("crowding-unequal-erosion", "concave-R45-w40",
           (RailWear((0.14, 0.08), "edges"), JunctionDamage(0.07, deposit_um_per_shot=0.0)),
           _scan(10.0, 7.0, 3.5, LOWER), note="wear strongest at the rail edges, unequal rails, insulator erosion"),
    Member("narrow-muzzle-bands-R70", "concave-R70-w54-f1",
           (RailWear((0.13, 0.11), "narrow", axial=Axial("muzzle")), AblationBands(n=4), InsulatorDeposit(offset_mm=4.0)),
           _scan(8.0, 6.0, 4.0, LOWER), note="narrow wear toward the muzzle, four ablation bands"),
    Member("lean-lower-convex-R100", "convex-R100-w46",
           (LeaningArmature((0.04, 0.18), lean=-0.7), JunctionDamage(0.0, deposit_um_per_shot=0.04)),
           _scan(9.0, 7.0, 3.0, UPPER), note="armature lean onto the lower rail, Al deposits at the junctions"),
    Member("wide-peak-pits-R80", "concave-R80-w56-f1.5",
           (RailWear((0.13, 0.12), "wide", axial=Axial("peak", peak_at=0.6)), InsulatorDeposit(), Pits(n=8)),
           _scan(10.0, 7.0, 4.0, UPPER), note="wide wear peaking partway, deposits, pits"),
    Member("fb-junction-R45", "concave-R45-w40", (RailWear((0.14, 0.12), "centre"), JunctionDamage()),
           _scan(9.0, 7.0, 4.0), True, "junction damage and a 5 mm foreign body"),
    Member("gouged-crowding-convex-R120", "convex-R120-w50",
           (RailWear((0.10, 0.10), "edges", axial=Axial("muzzle")), Gouges(8), RailDeposits(rails=(0,))),
           _scan(10.0, 8.0, 4.0), note="current crowding, many gouges, deposits on the upper rail"),
)

TUNING_SEEDS: tuple[int, ...] = (0, 1)
HELD_OUT_SEEDS: tuple[int, ...] = (102, 103)
SPLITS: dict[str, tuple[tuple[Member, ...], tuple[int, ...]]] = {"tuning": (TUNING, TUNING_SEEDS),
                                                                 "held-out": (HELD_OUT, HELD_OUT_SEEDS)}
MEMBERS: dict[str, Member] = {m.name: m for m in TUNING + HELD_OUT}


def split_of(member: Member | str) -> str:
    name = member if isinstance(member, str) else member.name
    return "tuning" if any(m.name == name for m in TUNING) else "held-out"


def bore_length_mm(n_frames: int, scan: ScanConfig | None = None) -> float:
    """The bore length a scan of ``n_frames`` covers (as ``bore bench accuracy`` sizes it)."""
    scan = scan or ScanConfig()
    return scan.z_start_mm + scan.step_mm * n_frames + 50.0


def member_scan(member: Member, n_frames: int, points_per_frame: int = 2000) -> ScanConfig:
    return ScanConfig(n_frames=n_frames, points_per_frame=points_per_frame, **dict(member.scan))


def member_bore(member: Member, seed: int, n_frames: int):
    """The member's bore for ``seed`` (its random features: sites, phases, bows, from the seed)."""
    profile = design_profile(member.design)
    length = bore_length_mm(n_frames)
    if member.damage is None:
        return LauncherModel.build(member.launcher_id, profile, seed=seed, bore_length_mm=length)
    return DamagedBore.build(member.launcher_id, profile, member.damage, seed=seed, bore_length_mm=length)


def simulate_member(member: Member, shots: int, seed: int, n_frames: int,
                    points_per_frame: int = 2000) -> SimulatedRun:
    """One inspection of the member's bore after ``shots``; all noise from (seed, shots, member)."""
    scan = member_scan(member, n_frames, points_per_frame)
    bore = member_bore(member, seed, n_frames)
    fb = default_foreign_body(bore, scan) if member.foreign_body else None
    rng = np.random.default_rng([seed, shots, zlib.crc32(member.name.encode())])
    return simulate_run(bore, shots, rng, scan, foreign_body=fb, notes=f"damage family member {member.name}")


def has_unworn_reference(member: Member, shots: int = 3000, seeds: tuple[int, ...] | None = None,
                         n_frames: int = 300, inset_mm: float = 1.0, tol_um: float = 10.0) -> bool:
    """Whether the member leaves surface unworn to fix the vertical offset: both edges of both rails,
    ``inset_mm`` inside each rail edge, within ``tol_um`` of the design along most of the scanned
    bore (the median over z: local features such as an ablation band or a gouge do not count) after
    ``shots``, for every seed of its split (``seeds`` None). On such members the pose, the deviation
    and the arch straightness have sure targets (issue 18 item 4); elsewhere they are judged by
    their stated uncertainty."""
    seeds = SPLITS[split_of(member)][1] if seeds is None else seeds
    scan = member_scan(member, n_frames)
    z = scan.z_start_mm + scan.step_mm * np.linspace(0, n_frames - 1, 400)
    for seed in seeds:
        bore = member_bore(member, seed, n_frames)
        prof = bore.profile
        for rail in RAIL_REGIONS:
            seg = prof.segments[prof.rails[rail].segment]
            for s in (seg.s0_mm + inset_mm, seg.s1_mm - inset_mm):
                dev_um = 1000.0 * np.abs(bore.deviation_mm(np.full(z.shape, s), z, shots))
                if np.median(dev_um) > tol_um:
                    return False
    return True


def _surface_by(bore, regions, axis: int):
    """For each of ``regions``: (coordinate along ``axis`` (0 x, 1 y), s_mm, point, normal), densely
    sampled and sorted by that coordinate."""
    prof = bore.profile
    out = []
    for region in regions:
        segs = [sg for sg in prof.segments if sg.region == region]
        s = np.concatenate([np.linspace(sg.s0_mm, sg.s1_mm, 2000, endpoint=False) for sg in segs])
        q, n = prof.point_at(s)
        order = np.argsort(q[:, axis])
        out.append((q[order, axis], s[order], q[order], n[order]))
    return out


def true_bore_size_mm(bore, shots: float, kind: str, position_mm, z_mm) -> np.ndarray:
    """The true bore size after ``shots`` at axial ``z_mm``: ``kind`` "height" (upper rail to lower
    rail at x = ``position_mm``) or "width" (left insulator to right insulator at y = ``position_mm``),
    the design's plus the two surfaces' deviations projected on that axis (first order in the
    deviation). ``position_mm`` and ``z_mm`` broadcast together."""
    if kind not in ("height", "width"):
        raise ValueError(f"expected 'height' or 'width', got {kind!r}")
    axis, other, regions = (0, 1, RAIL_REGIONS) if kind == "height" else (1, 0, ("right_insulator", "left_insulator"))
    pos, z = np.broadcast_arrays(np.asarray(position_mm, float), np.asarray(z_mm, float))
    ends = []
    for coord, s, _q, _n in _surface_by(bore, regions, axis):
        si = np.interp(pos, coord, s)
        qi, ni = bore.profile.point_at(si.ravel())
        dev = bore.deviation_mm(si.ravel(), z.ravel(), shots)
        ends.append(qi[:, other] + dev / ni[:, other])  # a surface moved by dev along n moves dev / n_other
    return np.abs(ends[0] - ends[1]).reshape(pos.shape)
