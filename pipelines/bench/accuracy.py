"""``bore bench accuracy``: simulate runs under the foundation issue's conditions and measure what
the tests assert (pose, roll, grid, foreign body, straightness, TrICP vs plain ICP), over several
seeds and at full run length, plus the wall time of each stage; the limits are ``ACCEPTANCE``."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from analytics.deviation import deviation_grid
from analytics.metrics import pose_errors
from analytics.registration import RegistrationConfig, register_frames
from analytics.straightness import axial_z_mm, straightness
from sensors.runformat import default_profile_path, load_profile
from sensors.simulator import LauncherModel, ScanConfig, default_foreign_body, simulate_run

from .targets import ACCEPTANCE


@dataclass(frozen=True)
class AccuracyRow:
    seed: int
    shots: int
    n_frames: int
    pose_p99_um: float
    roll_p99_mrad: float
    grid_p99_um: float
    fb_min_um: float
    fb_max_um: float
    side_rms_um: float
    arch_rms_um: float
    tricp_fb_offset_max_um: float  # worst of TrICP and the default (trimmed point-to-line) on foreign-body frames
    icp_fb_offset_min_um: float
    mean_iterations: float
    register_s: float
    grid_s: float


def accuracy_row(seed: int, shots: int, n_frames: int, scan: ScanConfig | None = None) -> AccuracyRow:
    """Simulate one run with a foreign body and measure every figure of the foundation issue."""
    profile = load_profile(default_profile_path())
    scan = scan or ScanConfig(n_frames=n_frames)
    launcher = LauncherModel.build("L01", profile, seed=seed,
                                   bore_length_mm=scan.z_start_mm + scan.step_mm * scan.n_frames + 50)
    fb = default_foreign_body(launcher, scan)
    sim = simulate_run(launcher, shots, np.random.default_rng([seed, shots]), scan, foreign_body=fb)
    frames = sim.padded()
    t0 = time.perf_counter()
    reg = register_frames(frames, profile)
    t1 = time.perf_counter()
    grid = deviation_grid(frames, reg, profile)
    t2 = time.perf_counter()
    tr = sim.truth
    off, roll, pose = pose_errors(reg.roll_rad, reg.tx_mm, reg.ty_mm, tr.roll_rad, tr.tx_mm, tr.ty_mm)
    dense = grid.dense(where=grid.trusted)  # every cell with enough support, junction bins included
    truth = sim.truth_grid_um(grid.bins.centres_mm, grid.bins.width_mm)
    s, z = grid.bins.centres_mm[None, :], tr.z_mm[:, None]
    edge = fb.covers(s, z, 2.0, 2 * scan.step_mm) & ~fb.covers(s, z, -2.0, -2 * scan.step_mm)
    use = np.isfinite(dense) & ~edge
    inside = fb.covers(s, z, -1.0, -1.0) & np.isfinite(dense)
    zz = axial_z_mm(sim.frames["range_mm"], scan.range_offset_mm, scan.reflector_to_laser_plane_mm)
    st = straightness(zz, np.stack([sim.frames["spot_x_mm"], sim.frames["spot_y_mm"]], 1), reg.roll_rad, reg.t_mm)
    hit = np.flatnonzero(np.abs(tr.z_mm - fb.z_mm) <= 0.5 * fb.length_z_mm - 1.0)

    def fb_offsets(method: str) -> np.ndarray:
        r = register_frames(frames.subset(hit), profile, RegistrationConfig(method=method))
        return pose_errors(r.roll_rad, r.tx_mm, r.ty_mm, tr.roll_rad[hit], tr.tx_mm[hit], tr.ty_mm[hit])[0]

    off_icp, off_tricp = fb_offsets("icp"), fb_offsets("tricp")
    return AccuracyRow(
        seed, shots, scan.n_frames, float(np.percentile(pose, 99)), float(np.percentile(roll, 99)),
        float(np.percentile(np.abs(dense - truth)[use], 99)), float(dense[inside].min()), float(dense[inside].max()),
        float(np.sqrt(np.mean((st.side_um - tr.side_um) ** 2))), float(np.sqrt(np.mean((st.arch_um - tr.arch_um) ** 2))),
        float(max(off[hit].max(), off_tricp.max())), float(off_icp.min()), float(reg.iterations.mean()),
        t1 - t0, t2 - t1)


def _limits() -> dict[str, tuple[str, float]]:
    """AccuracyRow figure -> (op, limit), from ACCEPTANCE."""
    a = ACCEPTANCE
    return {"pose_p99_um": ("<=", a.pose_p99_um), "roll_p99_mrad": ("<=", a.roll_p99_mrad),
            "grid_p99_um": ("<=", a.grid_p99_um),
            "fb_min_um": (">=", a.foreign_body_um - a.foreign_body_tol_um),
            "fb_max_um": ("<=", a.foreign_body_um + a.foreign_body_tol_um),
            "side_rms_um": ("<=", a.straightness_rms_um), "arch_rms_um": ("<=", a.straightness_rms_um),
            "tricp_fb_offset_max_um": ("<", a.tricp_fb_offset_um), "icp_fb_offset_min_um": (">", a.icp_fb_offset_um)}


ACCURACY_LIMITS = _limits()


def worst_rows(rows: list[AccuracyRow]) -> list[dict]:
    """Per limited figure: the worst value over ``rows``, its limit and whether it is met."""
    out = []
    for name, (op, limit) in ACCURACY_LIMITS.items():
        values = [getattr(r, name) for r in rows]
        worst = min(values) if op.startswith(">") else max(values)
        met = {"<=": worst <= limit, "<": worst < limit, ">=": worst >= limit, ">": worst > limit}[op]
        out.append({"figure": name, "worst": round(worst, 3), "limit": f"{op} {limit:g}", "met": bool(met)})
    return out
