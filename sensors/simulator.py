"""Simulated launchers and inspection runs, with their ground truth.

A :class:`LauncherModel` is a bore that deforms with shot count: rail wear deepest at the rail centre
and falling off towards the muzzle, ablation bands across the rails at fixed axial positions,
aluminium deposits on the insulators near the rails, local pits that appear and deepen, an optional
foreign body, and a centre line bent into a side and an arch bow. A :class:`ScanConfig` is the
trolley and its sensors: the trolley rolls (several degrees) and shifts (mm) as it drives, the
dot laser's range and spot are noisy, profile points are noisy, some are specular outliers, and a
sector of the ring is occluded by the forearm.

:func:`simulate_run` returns a :class:`SimulatedRun` (the ``bore-run/1`` tables plus the truth);
:func:`sensors.runformat.write_run` writes it. Everything random comes from the ``rng`` passed in,
except the launcher's own features, which come from its ``seed`` so that every inspection of one
launcher sees the same bore.
"""
from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass, replace
from datetime import datetime, timedelta, timezone

import numpy as np

from analytics.frames import PaddedFrames, pad_frames
from analytics.profile import RAIL_REGIONS, BoreProfile
from analytics.straightness import chord_deviation_um

from .runformat import run_id_for
from .trolley_geometry import TROLLEY


@dataclass(frozen=True)
class Pit:
    """A local pit (material loss, positive deviation): Gaussian in s and z, ``depth_mm`` at its
    centre reached ``mature_shots`` after it appears at ``born_shot``."""

    s_mm: float
    z_mm: float
    depth_mm: float
    sigma_s_mm: float = 1.5
    sigma_z_mm: float = 3.0
    born_shot: int = 0
    mature_shots: int = 1000

    def depth_at(self, shots: float) -> float:
        return self.depth_mm * float(np.clip((shots - self.born_shot) / self.mature_shots, 0.0, 1.0))


@dataclass(frozen=True)
class ForeignBody:
    """A block stuck on the bore surface: ``height_mm`` inside the contour over a rectangle of
    ``width_s_mm`` (contour) by ``length_z_mm`` (axial) centred at (s_mm, z_mm)."""

    s_mm: float
    z_mm: float
    height_mm: float = 5.0
    width_s_mm: float = 10.0
    length_z_mm: float = 30.0

    def covers(self, s: np.ndarray, z: np.ndarray, margin_s_mm: float = 0.0, margin_z_mm: float = 0.0):
        return ((np.abs(s - self.s_mm) <= 0.5 * self.width_s_mm + margin_s_mm)
                & (np.abs(z - self.z_mm) <= 0.5 * self.length_z_mm + margin_z_mm))


def bow_centre_line_mm(z_mm, shots: float, bore_length_mm: float, bow_side_mm: float, bow_arch_mm: float,
                       bow_growth_per_kshot: float) -> tuple[np.ndarray, np.ndarray]:
    """A centre line bent into a side and an arch bow (mm) that grow with shots."""
    z = np.asarray(z_mm, float)
    g = 1.0 + bow_growth_per_kshot * shots / 1000.0
    x = z / bore_length_mm
    side = g * bow_side_mm * (np.sin(np.pi * x) + 0.15 * np.sin(3 * np.pi * x))
    arch = g * bow_arch_mm * (np.sin(np.pi * x) - 0.1 * np.sin(2 * np.pi * x))
    return side, arch


@dataclass(frozen=True)
class LauncherModel:
    """A launcher's bore as a function of contour coordinate s, axial z and shot count.

    Rates are at the breech end and rail centre; wear decays towards ``muzzle_wear_fraction`` of
    that with the length scale ``wear_decay_mm``.
    """

    launcher_id: str
    profile: BoreProfile
    bore_length_mm: float = 6000.0
    rail_wear_um_per_shot: tuple[float, float] = (0.15, 0.13)  # upper, lower rail
    wear_decay_mm: float = 2000.0
    muzzle_wear_fraction: float = 0.45
    ablation_bands: tuple[tuple[float, float, float], ...] = ()  # (z_mm, sigma_z_mm, um_per_shot)
    deposit_um_per_shot: float = 0.04
    deposit_offset_mm: float = 6.0
    deposit_sigma_mm: float = 2.0
    pits: tuple[Pit, ...] = ()
    bow_side_mm: float = 0.35
    bow_arch_mm: float = -0.25
    bow_growth_per_kshot: float = 0.05  # relative growth of the bow per 1000 shots
    #: Shot counts at which the bore was maintained (rails re-profiled, deposits and pits removed):
    #: the surface deviation restarts from the design profile there and wears again from zero; pits
    #: born before the maintenance are gone. The centre line (bow) is not affected.
    maintenance_shots: tuple[int, ...] = ()

    @classmethod
    def build(cls, launcher_id: str, profile: BoreProfile, seed: int = 0, n_pits: int = 6,
              bore_length_mm: float = 6000.0, **overrides) -> "LauncherModel":
        """A launcher with features drawn from ``seed`` and the launcher id (same id, same bore)."""
        rng = np.random.default_rng([seed, zlib.crc32(launcher_id.encode())])
        rails = [profile.segments[profile.rails[r].segment] for r in RAIL_REGIONS]
        pits = []
        for _ in range(n_pits):
            seg = rails[rng.integers(2)]
            s = seg.s0_mm + seg.length_mm * rng.uniform(0.2, 0.8)
            pits.append(Pit(float(s), float(rng.uniform(0.1, 0.9) * bore_length_mm),
                            float(rng.uniform(0.05, 0.2)), born_shot=int(rng.integers(0, 1500))))
        bands = tuple((float(rng.uniform(0.05, 0.95) * bore_length_mm), float(rng.uniform(10, 30)),
                       float(rng.uniform(0.02, 0.06))) for _ in range(3))
        scale = rng.uniform(0.85, 1.15)
        params = dict(bore_length_mm=bore_length_mm,
                      rail_wear_um_per_shot=(0.15 * scale, 0.13 * scale),
                      ablation_bands=bands, pits=tuple(pits),
                      bow_side_mm=float(rng.uniform(0.2, 0.5) * rng.choice([-1, 1])),
                      bow_arch_mm=float(rng.uniform(0.15, 0.4) * rng.choice([-1, 1])))
        params.update(overrides)
        return cls(launcher_id, profile, **params)

    # ------------------------------------------------------------------ surface
    def _rail_coordinate(self, s: np.ndarray):
        """For each s: index of the rail it lies on (-1 if none) and u in [-1, 1] across it."""
        rail = np.full(s.shape, -1)
        u = np.zeros(s.shape)
        for k, name in enumerate(RAIL_REGIONS):
            seg = self.profile.segments[self.profile.rails[name].segment]
            m = (s >= seg.s0_mm) & (s < seg.s1_mm)
            rail[m] = k
            u[m] = 2.0 * (s[m] - seg.s0_mm) / seg.length_mm - 1.0
        return rail, u

    def _distance_to_rail_mm(self, s: np.ndarray) -> np.ndarray:
        per = self.profile.perimeter_mm
        ends = []
        for name in RAIL_REGIONS:
            seg = self.profile.segments[self.profile.rails[name].segment]
            ends += [seg.s0_mm, seg.s1_mm]
        d = np.abs(s[..., None] - np.asarray(ends))
        return np.minimum(d, per - d).min(axis=-1)

    def deviation_mm(self, s_mm, z_mm, shots: float, extra_pits: tuple[Pit, ...] = (),
                     foreign_body: ForeignBody | None = None) -> np.ndarray:
        """True surface deviation (mm, positive outside the design contour) at (s, z) after ``shots``.

        ``s_mm`` and ``z_mm`` broadcast together.
        """
        s, z = np.broadcast_arrays(np.mod(np.asarray(s_mm, float), self.profile.perimeter_mm),
                                   np.asarray(z_mm, float))
        reset = max((m for m in self.maintenance_shots if m <= shots), default=0)
        pit_shots = shots
        shots = shots - reset
        dev = np.zeros(s.shape)
        rail, u = self._rail_coordinate(s)
        on_rail = rail >= 0
        axial = self.muzzle_wear_fraction + (1 - self.muzzle_wear_fraction) * np.exp(-z / self.wear_decay_mm)
        rate = np.where(rail == 0, self.rail_wear_um_per_shot[0], self.rail_wear_um_per_shot[1])
        dev += np.where(on_rail, 1e-3 * rate * shots * axial * np.cos(0.5 * np.pi * u) ** 2, 0.0)
        for zb, sig, r in self.ablation_bands:
            dev += np.where(on_rail, 1e-3 * r * shots * np.exp(-0.5 * ((z - zb) / sig) ** 2) * (1 - u * u), 0.0)
        if self.deposit_um_per_shot:
            d = self._distance_to_rail_mm(s)
            bump = np.exp(-0.5 * ((d - self.deposit_offset_mm) / self.deposit_sigma_mm) ** 2)
            along = 1.0 + 0.3 * np.sin(2 * np.pi * z / 900.0)
            dev -= np.where(on_rail, 0.0, 1e-3 * self.deposit_um_per_shot * shots * bump * along)
        per = self.profile.perimeter_mm
        for pit in self.pits + tuple(extra_pits):
            if reset and pit.born_shot < reset:
                continue
            depth = pit.depth_at(pit_shots)
            if depth <= 0:
                continue
            ds = np.mod(s - pit.s_mm + 0.5 * per, per) - 0.5 * per
            dev += depth * np.exp(-0.5 * ((ds / pit.sigma_s_mm) ** 2 + ((z - pit.z_mm) / pit.sigma_z_mm) ** 2))
        if foreign_body is not None:
            dev = np.where(foreign_body.covers(s, z), -foreign_body.height_mm, dev)
        return dev

    def centre_line_mm(self, z_mm, shots: float) -> tuple[np.ndarray, np.ndarray]:
        """Bore centre line (side u, arch v) in mm at axial z, relative to a straight line."""
        return bow_centre_line_mm(z_mm, shots, self.bore_length_mm, self.bow_side_mm, self.bow_arch_mm,
                                  self.bow_growth_per_kshot)

    def describe(self) -> dict:
        d = asdict(self)
        d.pop("profile")
        d["profile_name"] = self.profile.name
        return d


@dataclass(frozen=True)
class ScanConfig:
    """The trolley, its sensors and the scan."""

    n_frames: int = 800
    step_mm: float = TROLLEY.step_mm
    z_start_mm: float = TROLLEY.z_start_mm
    points_per_frame: int = 2000
    point_noise_um: float = 10.0
    outlier_fraction: float = 0.008
    occlusion_deg: float = 7.0
    #: centre of the occluded sector, degrees about the profile centroid (90: upper rail, -90: lower
    #: rail, 0/180: an insulator); None draws it per run from the rng, as before
    occlusion_centre_deg: float | None = None
    max_roll_deg: float = 4.0
    max_offset_mm: float = 2.0
    range_noise_mm: float = 0.02
    step_jitter_mm: float = 0.2
    spot_noise_um: float = 3.0
    spot_dropout: float = 0.0
    beam_offset_mm: tuple[float, float] = (0.6, -0.4)
    beam_tilt_rad: tuple[float, float] = (2e-5, -1e-5)
    range_offset_mm: float = TROLLEY.range_offset_mm
    reflector_to_laser_plane_mm: float = TROLLEY.reflector_to_laser_plane_mm
    wheelbase_mm: float = TROLLEY.wheelbase_mm
    trolley_id: str = "T-SIM"
    frame_rate_hz: float = 6.0


@dataclass(frozen=True)
class RunTruth:
    """Ground truth of a simulated run. Arrays have shape (F,) over frames."""

    z_mm: np.ndarray
    roll_rad: np.ndarray
    tx_mm: np.ndarray
    ty_mm: np.ndarray
    centre_side_mm: np.ndarray
    centre_arch_mm: np.ndarray
    side_um: np.ndarray
    arch_um: np.ndarray
    foreign_body: ForeignBody | None
    extra_pits: tuple[Pit, ...]

    def subset(self, rows: np.ndarray) -> "RunTruth":
        """The truth of the frames at positions ``rows``."""
        return replace(self, **{k: getattr(self, k)[rows] for k in
                                ("z_mm", "roll_rad", "tx_mm", "ty_mm", "centre_side_mm", "centre_arch_mm",
                                 "side_um", "arch_um")})


@dataclass(frozen=True)
class SimulatedRun:
    """A simulated ``bore-run/1`` run: metadata, the two tables as arrays, and the truth."""

    meta: dict
    frames: dict[str, np.ndarray]
    points: dict[str, np.ndarray]
    truth: RunTruth
    launcher: LauncherModel
    shots: int
    scan: ScanConfig

    def truth_grid_um(self, s_centres_mm: np.ndarray, bin_mm=1.0, samples: int = 5) -> np.ndarray:
        """True deviation (um) per frame and contour bin (F, B): the median of the surface over the
        bin, sampled at ``samples`` points across it. ``bin_mm`` is the bins' width, one number or
        one per bin (B,) (``ContourBins.width_mm``: bins laid per segment differ at segment ends)."""
        off = (np.arange(samples) + 0.5) / samples - 0.5
        width = np.broadcast_to(np.asarray(bin_mm, float), np.shape(s_centres_mm))
        s = np.asarray(s_centres_mm)[None, :, None] + width[None, :, None] * off[None, None, :]
        z = self.truth.z_mm[:, None, None]
        dev = self.launcher.deviation_mm(s, z, self.shots, self.truth.extra_pits, self.truth.foreign_body)
        return 1000.0 * np.median(dev, axis=-1)

    def padded(self) -> PaddedFrames:
        """The run's points as padded per-frame arrays (what registration takes), every frame kept."""
        p = self.points
        return pad_frames(p["frame"], np.stack([p["x_mm"], p["y_mm"]], axis=1).astype(float),
                          len(self.frames["frame"]))


def _smooth(rng: np.random.Generator, z: np.ndarray, amplitude: float, wavelengths=(1500.0, 430.0)) -> np.ndarray:
    """A smooth random function of z bounded by ``amplitude``."""
    w = np.array([0.65, 0.35])
    ph = rng.uniform(0, 2 * np.pi, size=2)
    sig = sum(wi * np.sin(2 * np.pi * z / lam + p) for wi, lam, p in zip(w, wavelengths, ph))
    return amplitude * sig * rng.uniform(0.7, 1.0)


def simulate_run(launcher: LauncherModel, shots: int, rng: np.random.Generator,
                 scan: ScanConfig = ScanConfig(), run_id: str | None = None, repeat: int = 0,
                 foreign_body: ForeignBody | None = None, extra_pits: tuple[Pit, ...] = (),
                 notes: str = "simulated") -> SimulatedRun:
    """Simulate one inspection of ``launcher`` after ``shots`` shots. All noise comes from ``rng``."""
    profile = launcher.profile
    f = scan.n_frames
    frame = np.arange(f, dtype=np.int32)
    z_true = scan.z_start_mm + scan.step_mm * frame + rng.uniform(-1, 1, f) * scan.step_jitter_mm
    roll = np.deg2rad(_smooth(rng, z_true, scan.max_roll_deg)) + rng.normal(0, 2e-4, f)
    tx = _smooth(rng, z_true, 0.7 * scan.max_offset_mm) + rng.normal(0, 0.01, f)
    ty = _smooth(rng, z_true, 0.7 * scan.max_offset_mm) + rng.normal(0, 0.01, f)

    # profile points, long format
    n_pts = np.maximum(rng.normal(scan.points_per_frame, 0.03 * scan.points_per_frame, f).astype(int), 10)
    fi = np.repeat(np.arange(f), n_pts)
    starts = np.repeat(np.cumsum(n_pts) - n_pts, n_pts)
    k = np.arange(fi.size) - starts
    phase = rng.uniform(0, 1, f)
    s = (k + phase[fi] + rng.uniform(-0.4, 0.4, fi.size)) / n_pts[fi] * profile.perimeter_mm
    s = np.mod(s, profile.perimeter_mm)
    q, nrm = profile.point_at(s)
    dev = launcher.deviation_mm(s, z_true[fi], shots, extra_pits, foreign_body)
    p = q + dev[:, None] * nrm
    centre = np.asarray(profile.centroid)
    ray = p - centre
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    p += ray * rng.normal(0, scan.point_noise_um * 1e-3, fi.size)[:, None]
    out = rng.uniform(size=fi.size) < scan.outlier_fraction
    sign = np.where(rng.uniform(size=out.sum()) < 0.7, 1.0, -1.0)
    p[out] += ray[out] * (sign * rng.uniform(0.3, 4.0, out.sum()))[:, None]
    ang = np.rad2deg(np.arctan2(ray[:, 1], ray[:, 0]))
    occ_centre = rng.uniform(-180, 180)  # drawn even when fixed: the rest of the stream is unchanged
    if scan.occlusion_centre_deg is not None:
        occ_centre = float(scan.occlusion_centre_deg)
    occluded = np.abs(np.mod(ang - occ_centre + 180, 360) - 180) <= 0.5 * scan.occlusion_deg
    keep = ~occluded
    fi, p = fi[keep], p[keep]
    # bore frame -> laser-plane frame: p_plane = R(-roll) (p - t)
    c, sn = np.cos(roll[fi]), np.sin(roll[fi])
    dx, dy = p[:, 0] - tx[fi], p[:, 1] - ty[fi]
    x_plane = c * dx + sn * dy
    y_plane = -sn * dx + c * dy

    # dot laser: a straight beam; its spot on the trolley's reflector, in the laser-plane frame
    side, arch = launcher.centre_line_mm(z_true, shots)
    bx = scan.beam_offset_mm[0] + scan.beam_tilt_rad[0] * z_true - side - tx
    by = scan.beam_offset_mm[1] + scan.beam_tilt_rad[1] * z_true - arch - ty
    c, sn = np.cos(roll), np.sin(roll)
    spot_x = c * bx + sn * by + rng.normal(0, scan.spot_noise_um * 1e-3, f)
    spot_y = -sn * bx + c * by + rng.normal(0, scan.spot_noise_um * 1e-3, f)
    lost = rng.uniform(size=f) < scan.spot_dropout
    spot_x[lost] = np.nan
    spot_y[lost] = np.nan
    range_mm = z_true - scan.range_offset_mm - scan.reflector_to_laser_plane_mm + rng.normal(0, scan.range_noise_mm, f)

    rid = run_id or run_id_for(launcher.launcher_id, shots, repeat)
    started = datetime(2026, 1, 5, 8, 0, tzinfo=timezone.utc) + timedelta(days=shots / 20.0, hours=repeat)
    meta = {
        "format": "bore-run/1", "run_id": rid, "launcher_id": launcher.launcher_id,
        "shot_count": int(shots), "started_at": started.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "profile": "profile.json",
        "trolley": {"id": scan.trolley_id, "wheelbase_mm": scan.wheelbase_mm, "step_mm": scan.step_mm,
                    "reflector_to_laser_plane_mm": scan.reflector_to_laser_plane_mm},
        "range_offset_mm": scan.range_offset_mm, "notes": notes,
    }
    frames = {"frame": frame, "range_mm": range_mm, "spot_x_mm": spot_x, "spot_y_mm": spot_y,
              "t_s": frame / scan.frame_rate_hz}
    points = {"frame": frame[fi], "x_mm": x_plane.astype(np.float32), "y_mm": y_plane.astype(np.float32)}
    truth = RunTruth(z_true, roll, tx, ty, side, arch,
                     chord_deviation_um(z_true, side), chord_deviation_um(z_true, arch),
                     foreign_body, tuple(extra_pits))
    return SimulatedRun(meta, frames, points, truth, launcher, int(shots), scan)


def default_foreign_body(launcher: LauncherModel, scan: ScanConfig, region: str = "left_insulator") -> ForeignBody:
    """A 5 mm foreign body at the middle of an insulator, a third of the way along the scan."""
    prof = launcher.profile
    seg = next((sg for sg in prof.segments if sg.region == region), None)
    if seg is None:
        seg = max((sg for sg in prof.segments if sg.region not in RAIL_REGIONS), key=lambda g: g.length_mm)
    z = scan.z_start_mm + scan.step_mm * scan.n_frames / 3
    return ForeignBody(seg.s0_mm + 0.5 * seg.length_mm, z)


def with_scan(scan: ScanConfig, **kw) -> ScanConfig:
    return replace(scan, **kw)


def save_run(sim: SimulatedRun, run_dir, truth_bin_mm: float = 1.0):
    """Write a simulated run as ``bore-run/1`` plus its ground truth under ``truth/``:
    ``truth/frames.parquet`` (true z, pose, centre line and straightness per frame),
    ``truth/grid.parquet`` (true deviation per frame and contour bin) and ``truth/model.json``."""
    import json

    from analytics.deviation import ContourBins

    from .runformat import write_run

    tr = sim.truth
    bins = ContourBins.for_profile(sim.launcher.profile, truth_bin_mm)
    grid = sim.truth_grid_um(bins.centres_mm, bins.width_mm)
    f, b = grid.shape
    truth_frames = {"frame": sim.frames["frame"], "z_mm": tr.z_mm, "roll_rad": tr.roll_rad,
                    "tx_mm": tr.tx_mm, "ty_mm": tr.ty_mm, "centre_side_mm": tr.centre_side_mm,
                    "centre_arch_mm": tr.centre_arch_mm, "side_um": tr.side_um, "arch_um": tr.arch_um}
    truth_grid = {"frame": np.repeat(sim.frames["frame"], b), "bin": np.tile(np.arange(b, dtype=np.int32), f),
                  "s_mm": np.tile(bins.centres_mm, f), "deviation_um": grid.ravel().astype(np.float32)}
    model = {"shots": sim.shots, "launcher": sim.launcher.describe(), "scan": asdict(sim.scan),
             "foreign_body": asdict(tr.foreign_body) if tr.foreign_body else None,
             "extra_pits": [asdict(p) for p in tr.extra_pits], "truth_bin_mm": truth_bin_mm}
    extra = {"truth/frames.parquet": truth_frames, "truth/grid.parquet": truth_grid,
             "truth/model.json": (json.dumps(model, indent=2, default=float) + "\n").encode()}
    return write_run(run_dir, sim.meta, sim.frames, sim.points, sim.launcher.profile, extra)
