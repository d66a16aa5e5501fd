"""``bore bench registration``: the method's comparison (its Table 2) -- each coarse method followed
by TrICP, plain ICP, point-to-line (the default) and Open3D's ICP as the peer -- on the same frames,
with pose errors against the simulated truth; then live registration throughput. The targets are
``BENCH_TARGETS`` (registration_s, speedup_over_open3d_x, live_frames_per_s) and ``ACCEPTANCE.pose_p99_um``."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from analytics.frames import PaddedFrames
from analytics.metrics import pose_errors
from analytics.registration import RegistrationConfig, coarse_register, fine_register, register_stream
from sensors.runformat import read_run

from ._common import simulated, timed
from .targets import ACCEPTANCE, BENCH_TARGETS

TABLE2_COARSE = [("none", "none"), ("LS-circle (roll and offset)", "ls-circle"),
                 ("RANSAC-circle (roll and offset)", "ransac-circle"),
                 ("RANSAC-circle + LS-parabola", "ransac-circle+ls-parabola"),
                 ("RANSAC-circle + RANSAC-parabola", "ransac-circle+ransac-parabola"),
                 ("LS-circle + LS-parabola", "ls")]


@dataclass(frozen=True)
class BenchRun:
    """Frames to register, and the true poses when they are known (simulated runs)."""

    frames: PaddedFrames
    profile: object
    truth: object | None
    label: str


def bench_run(run_dir=None, n_frames: int = 833, points: int = 2000, shots: int = 300, seed: int = 0) -> BenchRun:
    """The run to benchmark: ``run_dir`` (with ``truth/frames.parquet`` if it is simulated), or a
    simulated run under the foundation issue's conditions."""
    if run_dir is not None:
        run = read_run(run_dir)
        truth = None
        tf = Path(run_dir) / "truth" / "frames.parquet"
        if tf.exists():
            t = pq.read_table(tf).to_pydict()
            keep = np.isin(np.asarray(t["frame"]), run.frame)
            truth = {k: np.asarray(v)[keep] for k, v in t.items()}
        frames = run.points if isinstance(run.points, PaddedFrames) else run.points.padded()
        return BenchRun(frames, run.profile, truth, str(run_dir))
    sim = simulated(n_frames, points, shots, seed)
    tr = sim.truth
    truth = {"roll_rad": tr.roll_rad, "tx_mm": tr.tx_mm, "ty_mm": tr.ty_mm}
    return BenchRun(sim.padded(), sim.launcher.profile, truth,
                    f"simulated: {n_frames} frames x ~{points} points, {shots} shots, seed {seed}")


def _errors(roll, t, truth):
    if truth is None:
        return float("nan"), float("nan"), float("nan")
    off, rl, pose = pose_errors(roll, t[:, 0], t[:, 1], truth["roll_rad"], truth["tx_mm"], truth["ty_mm"])
    return (float(np.nanpercentile(pose, 99)), float(np.nanpercentile(rl, 99)),
            float(np.nanpercentile(off, 99)))


def open3d_icp(frames: PaddedFrames, profile, roll0, t0, spacing_mm: float = 0.05,
               max_distance_mm: float = 1.0, max_iteration: int = 100):
    """The peer: Open3D's point-to-point ICP, frame by frame, against a dense sampling of the design
    profile (``spacing_mm``), started from the given poses. Returns roll (F,), t (F, 2), iterations."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    design, _ = profile.sample(spacing_mm)
    target = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.c_[design, np.zeros(len(design))]))
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=max_iteration)
    est = reg.TransformationEstimationPointToPoint()
    roll = np.full(frames.n_frames, np.nan)
    t = np.full((frames.n_frames, 2), np.nan)
    for f in range(frames.n_frames):
        p = frames.xy[f, :frames.counts[f]]
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.c_[p, np.zeros(len(p))]))
        c, s = np.cos(roll0[f]), np.sin(roll0[f])
        init = np.array([[c, -s, 0, t0[f, 0]], [s, c, 0, t0[f, 1]], [0, 0, 1, 0], [0, 0, 0, 1.0]])
        res = reg.registration_icp(src, target, max_distance_mm, init, est, crit)
        m = np.asarray(res.transformation)
        roll[f], t[f] = np.arctan2(m[1, 0], m[0, 0]), m[:2, 3]
    return roll, t


def registration_table(br: BenchRun, repeats: int = 3, with_open3d: bool = True, rng_seed: int = 0):
    """Rows of the method-comparison table (Table 2) plus plain ICP, point-to-line and Open3D."""
    frames, profile = br.frames, br.profile
    warm = frames.subset(np.arange(min(4, frames.n_frames)))
    rows = []

    def run(label, coarse, method):
        cfg = RegistrationConfig(coarse=coarse, method=method)
        rng = np.random.default_rng(rng_seed)
        co = coarse_register(warm, profile, cfg, rng)          # compile / load kernels outside the timing
        fine_register(warm, profile, co.roll_rad, np.c_[co.tx_mm, co.ty_mm], cfg)
        if coarse == "none":
            tc, (r0, t0) = 0.0, (np.zeros(frames.n_frames), np.zeros((frames.n_frames, 2)))
        else:
            tc, co = timed(lambda: coarse_register(frames, profile, cfg, np.random.default_rng(rng_seed)), repeats)
            r0, t0 = co.roll_rad, np.c_[co.tx_mm, co.ty_mm]
        tf, (roll, t, rms, it, conv) = timed(lambda: fine_register(frames, profile, r0, t0, cfg), repeats)
        pose, rl, off = _errors(roll, t, br.truth)
        c_pose = _errors(r0, t0, br.truth)[0]
        rows.append({"coarse": label, "fine": method, "coarse_s": tc, "fine_s": tf, "total_s": tc + tf,
                     "mean_iterations": float(it.mean()), "converged_pct": 100.0 * float(conv.mean()),
                     "coarse_pose_p99_um": c_pose, "pose_p99_um": pose, "roll_p99_mrad": rl, "offset_p99_um": off})
        return r0, t0

    for label, coarse in TABLE2_COARSE:
        r0, t0 = run(label, coarse, "tricp")
    run("LS-circle + LS-parabola", "ls", "icp")
    run("LS-circle + LS-parabola", "ls", "p2l")
    if with_open3d:
        # the peer as a user would run it: Open3D alone, from the identity (it has no coarse stage;
        # 5 mm correspondences to reach 4 degrees of roll and 2 mm of offset) ...
        f = frames.n_frames
        tf, (roll, t) = timed(lambda: open3d_icp(frames, profile, np.zeros(f), np.zeros((f, 2)),
                                                  max_distance_mm=5.0), 1)
        pose, rl, off = _errors(roll, t, br.truth)
        rows.append({"coarse": "none", "fine": "open3d-icp (peer)", "coarse_s": 0.0, "fine_s": tf, "total_s": tf,
                     "mean_iterations": float("nan"), "converged_pct": float("nan"),
                     "coarse_pose_p99_um": _errors(np.zeros(f), np.zeros((f, 2)), br.truth)[0],
                     "pose_p99_um": pose, "roll_p99_mrad": rl, "offset_p99_um": off})
        # ... and as the fine stage only, from our LS coarse poses
        cfg = RegistrationConfig()
        tc, co = timed(lambda: coarse_register(frames, profile, cfg), 1)
        r0, t0 = co.roll_rad, np.c_[co.tx_mm, co.ty_mm]
        tf, (roll, t) = timed(lambda: open3d_icp(frames, profile, r0, t0), 1)
        pose, rl, off = _errors(roll, t, br.truth)
        rows.append({"coarse": "LS-circle + LS-parabola", "fine": "open3d-icp (peer)", "coarse_s": tc,
                     "fine_s": tf, "total_s": tc + tf, "mean_iterations": float("nan"),
                     "converged_pct": float("nan"), "coarse_pose_p99_um": _errors(r0, t0, br.truth)[0],
                     "pose_p99_um": pose, "roll_p99_mrad": rl, "offset_p99_um": off})
    return rows


def default_stages(br: BenchRun, repeats: int = 3) -> list[dict]:
    """The default registration as configured (``RegistrationConfig()``), stage by stage, each stage
    timed from the previous stage's output (best of ``repeats``), beside the plain point-to-line fit
    (LS coarse + p2l, no refinement) timed in the same call; the last row is the default's total over
    the plain fit's (``default_over_plain_x``)."""
    from analytics.bore_registration import apply_correction, grid_at_refined_poses, grid_settings, repair_mode_jumps
    from analytics.deviation import DeviationConfig, deviation_grid
    from analytics.registration import register_frames
    from analytics.registration_types import RegistrationResult
    from analytics.gridrefine import grid_refine
    from analytics.refine import refine_register

    frames, profile = br.frames, br.profile
    cfg = RegistrationConfig()
    warm = frames.subset(np.arange(min(16, frames.n_frames)))
    dcfg = DeviationConfig()
    deviation_grid(warm, register_frames(warm, profile, cfg), profile, dcfg)   # compile / load the kernels first
    rows = []
    tc, co = timed(lambda: coarse_register(frames, profile, cfg), repeats)
    r0, t0 = co.roll_rad, np.c_[co.tx_mm, co.ty_mm]
    tf, (roll, t, rms, it, conv) = timed(lambda: fine_register(frames, profile, r0, t0, cfg), repeats)
    rows.append({"stage": "coarse (LS circles + parabolas)", "seconds": tc})
    rows.append({"stage": "fine (trimmed point-to-line)", "seconds": tf})
    plain = tc + tf
    total = plain
    if cfg.refined:
        ts, (roll, t, rms, _) = timed(lambda: refine_register(frames, profile, roll, t, cfg), repeats)
        rows.append({"stage": f"refine ({cfg.refine}, per frame)", "seconds": ts})
        total += ts
    if cfg.grid_refined:
        f = frames.n_frames
        reg = RegistrationResult(roll, t[:, 0], t[:, 1], rms, it, conv, r0, t0[:, 0], t0[:, 1],
                                 np.ones(f, bool), np.full(f, "ok", dtype=object))
        tj, (reg, _) = timed(lambda: repair_mode_jumps(frames, profile, reg, cfg), repeats)
        rows.append({"stage": "frames jumping off their neighbours' pose, registered again", "seconds": tj})
        total += tj
        tg, grid = timed(lambda: deviation_grid(frames, reg, profile, dcfg), repeats)
        tr, corr = timed(lambda: grid_refine(grid, profile, **grid_settings(cfg)), repeats)
        refined = apply_correction(reg, corr)
        tk, (_, again) = timed(lambda: grid_at_refined_poses(frames, profile, grid, corr, refined, dcfg), repeats)
        moved = ("grid refine: the grid computed again at the refined poses (a correction over REGRID_SLIDE_UM)"
                 if again else "grid refine: the grid moved to the refined poses")
        rows.append({"stage": "(the deviation grid at the fine poses: the deviation stage's own work, done once "
                              "here instead of after; not counted)", "seconds": tg})
        rows.append({"stage": "grid refine: the fit (eq. G1-G3)", "seconds": tr})
        rows.append({"stage": moved, "seconds": tk})
        total += tr + tk
    rows.append({"stage": f"default total (refine = {cfg.refine!r})", "seconds": total})
    rows.append({"stage": "plain point-to-line fit (coarse + fine), same run", "seconds": plain})
    rows.append({"stage": "default_over_plain_x", "seconds": total / plain})
    return rows


def live_table(br: BenchRun, chunks=(1, 8, 32)):
    """Throughput of live registration (frames pushed one by one, registered ``chunk`` at a time)."""
    frames = [(f, br.frames.xy[f, :br.frames.counts[f]]) for f in range(br.frames.n_frames)]
    list(register_stream(frames[:4], br.profile, chunk_frames=2))  # warm the kernels
    rows = []
    for chunk in chunks:
        t0 = time.perf_counter()
        n = sum(1 for _ in register_stream(iter(frames), br.profile, chunk_frames=chunk))
        dt = time.perf_counter() - t0
        rows.append({"chunk_frames": chunk, "frames": n, "seconds": dt, "frames_per_s": n / dt})
    return rows


def summary_rows(rows: list[dict], live: list[dict], stages: list[dict] | None = None) -> list[dict]:
    """The figures against their targets: the default's time and pose error, the speed-up over the
    Open3D peer, live throughput."""
    default = next(r for r in rows if r["fine"] == "p2l")
    t = BENCH_TARGETS
    out = [_row(t["registration_s"], "plain point-to-line total_s (LS coarse + p2l, no refinement)",
                default["total_s"]),
           {"figure": "default pose_p99_um", "value": default["pose_p99_um"],
            "target": f"<= {ACCEPTANCE.pose_p99_um:g} um", "met": bool(default["pose_p99_um"] <= ACCEPTANCE.pose_p99_um)},
           _row(t["live_frames_per_s"], "live frames_per_s (chunk 1)", live[0]["frames_per_s"])]
    if stages:
        ratio = next(r["seconds"] for r in stages if r["stage"] == "default_over_plain_x")
        out.insert(1, _row(t["default_over_plain_x"], "default registration as configured / plain fit (x)", ratio))
    peers = [r for r in rows if r["fine"].startswith("open3d")]
    if peers:
        alone, fine_only = peers
        out[1:1] = [_row(t["speedup_over_open3d_x"], "speed-up over Open3D alone (its total / ours, x)",
                         alone["total_s"] / default["total_s"]),
                    {"figure": "speed-up over Open3D as a fine stage (its fine_s / ours, x)",
                     "value": fine_only["fine_s"] / default["fine_s"], "target": "(fine stage only)", "met": None}]
    return out


def _row(target, figure: str, value: float) -> dict:
    return {"figure": figure, "value": value, "target": target.text(), "met": target.met(value)}
