"""Benchmarks: measured figures against the issues' limits, printed as tables.

``accuracy`` simulates runs under the foundation issue's conditions and measures what the tests
assert (pose, roll, grid, foreign body, straightness, TrICP vs plain ICP), over several seeds and at
full run length, plus the wall time of each stage.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from analytics.deviation import deviation_grid
from analytics.frames import PaddedFrames, pad_frames
from analytics.registration import RegistrationConfig, register_frames
from analytics.straightness import axial_z_mm, straightness
from sensors.runformat import default_profile_path, load_profile
from sensors.simulator import LauncherModel, ScanConfig, default_foreign_body, simulate_run

JUNCTION_MARGIN_MM = 3.0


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


def _padded(sim) -> PaddedFrames:
    p = sim.points
    return pad_frames(p["frame"], np.stack([p["x_mm"], p["y_mm"]], axis=1).astype(float), len(sim.frames["frame"]))


def accuracy_row(seed: int, shots: int, n_frames: int, scan: ScanConfig | None = None) -> AccuracyRow:
    """Simulate one run with a foreign body and measure every figure of the foundation issue."""
    profile = load_profile(default_profile_path())
    scan = scan or ScanConfig(n_frames=n_frames)
    launcher = LauncherModel.build("L01", profile, seed=seed,
                                   bore_length_mm=scan.z_start_mm + scan.step_mm * scan.n_frames + 50)
    fb = default_foreign_body(launcher, scan)
    sim = simulate_run(launcher, shots, np.random.default_rng([seed, shots]), scan, foreign_body=fb)
    frames = _padded(sim)
    t0 = time.perf_counter()
    reg = register_frames(frames, profile)
    t1 = time.perf_counter()
    grid = deviation_grid(frames, reg, profile)
    t2 = time.perf_counter()
    tr = sim.truth
    off = 1000 * np.hypot(reg.tx_mm - tr.tx_mm, reg.ty_mm - tr.ty_mm)
    roll = 1000 * np.abs(reg.roll_rad - tr.roll_rad)
    dense = grid.dense()
    truth = sim.truth_grid_um(grid.bins.centres_mm)
    s, z = grid.bins.centres_mm[None, :], tr.z_mm[:, None]
    edge = fb.covers(s, z, 2.0, 2 * scan.step_mm) & ~fb.covers(s, z, -2.0, -2 * scan.step_mm)
    use = np.isfinite(dense) & (grid.bins.junction_distance_mm >= JUNCTION_MARGIN_MM)[None, :] & ~edge
    inside = fb.covers(s, z, -1.0, -1.0) & np.isfinite(dense)
    zz = axial_z_mm(sim.frames["range_mm"], scan.range_offset_mm, scan.reflector_to_laser_plane_mm)
    st = straightness(zz, np.stack([sim.frames["spot_x_mm"], sim.frames["spot_y_mm"]], 1), reg.roll_rad, reg.t_mm)
    hit = np.flatnonzero(np.abs(tr.z_mm - fb.z_mm) <= 0.5 * fb.length_z_mm - 1.0)
    icp = register_frames(frames.subset(hit), profile, RegistrationConfig(method="icp"))
    off_icp = 1000 * np.hypot(icp.tx_mm - tr.tx_mm[hit], icp.ty_mm - tr.ty_mm[hit])
    tricp = register_frames(frames.subset(hit), profile, RegistrationConfig(method="tricp"))
    off_tricp = 1000 * np.hypot(tricp.tx_mm - tr.tx_mm[hit], tricp.ty_mm - tr.ty_mm[hit])
    return AccuracyRow(
        seed, shots, scan.n_frames, float(np.percentile(off + 40 * roll, 99)), float(np.percentile(roll, 99)),
        float(np.percentile(np.abs(dense - truth)[use], 99)), float(dense[inside].min()), float(dense[inside].max()),
        float(np.sqrt(np.mean((st.side_um - tr.side_um) ** 2))), float(np.sqrt(np.mean((st.arch_um - tr.arch_um) ** 2))),
        float(max(off[hit].max(), off_tricp.max())), float(off_icp.min()), float(reg.iterations.mean()),
        t1 - t0, t2 - t1)


LIMITS = {"pose_p99_um": "<= 10", "roll_p99_mrad": "<= 0.25", "grid_p99_um": "<= 20",
          "fb_min_um": ">= -5025", "fb_max_um": "<= -4975", "side_rms_um": "<= 10", "arch_rms_um": "<= 10",
          "tricp_fb_offset_max_um": "< 10", "icp_fb_offset_min_um": "> 100"}


# ---------------------------------------------------------------------------- registration (Table 2)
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
    from sensors.runformat import read_run

    if run_dir is not None:
        from pathlib import Path

        import pyarrow.parquet as pq

        run = read_run(run_dir)
        truth = None
        tf = Path(run_dir) / "truth" / "frames.parquet"
        if tf.exists():
            t = pq.read_table(tf).to_pydict()
            keep = np.isin(np.asarray(t["frame"]), run.frame)
            truth = {k: np.asarray(v)[keep] for k, v in t.items()}
        return BenchRun(run.points, run.profile, truth, str(run_dir))
    profile = load_profile(default_profile_path())
    launcher = LauncherModel.build("L01", profile, seed=seed)
    scan = ScanConfig(n_frames=n_frames, points_per_frame=points)
    sim = simulate_run(launcher, shots, np.random.default_rng([seed, shots]), scan)
    tr = sim.truth
    truth = {"roll_rad": tr.roll_rad, "tx_mm": tr.tx_mm, "ty_mm": tr.ty_mm}
    return BenchRun(_padded(sim), profile, truth,
                    f"simulated: {n_frames} frames x ~{points} points, {shots} shots, seed {seed}")


def _errors(roll, t, truth):
    if truth is None:
        return float("nan"), float("nan"), float("nan")
    off = 1000 * np.hypot(t[:, 0] - truth["tx_mm"], t[:, 1] - truth["ty_mm"])
    rl = 1000 * np.abs(roll - truth["roll_rad"])
    return (float(np.nanpercentile(off + 40 * rl, 99)), float(np.nanpercentile(rl, 99)),
            float(np.nanpercentile(off, 99)))


def _timed(fn, repeats: int):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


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
    from analytics.registration import RegistrationConfig, coarse_register, fine_register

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
            tc, co = _timed(lambda: coarse_register(frames, profile, cfg, np.random.default_rng(rng_seed)), repeats)
            r0, t0 = co.roll_rad, np.c_[co.tx_mm, co.ty_mm]
        tf, (roll, t, rms, it, conv) = _timed(lambda: fine_register(frames, profile, r0, t0, cfg), repeats)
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
        tf, (roll, t) = _timed(lambda: open3d_icp(frames, profile, np.zeros(f), np.zeros((f, 2)),
                                                  max_distance_mm=5.0), 1)
        pose, rl, off = _errors(roll, t, br.truth)
        rows.append({"coarse": "none", "fine": "open3d-icp (peer)", "coarse_s": 0.0, "fine_s": tf, "total_s": tf,
                     "mean_iterations": float("nan"), "converged_pct": float("nan"),
                     "coarse_pose_p99_um": _errors(np.zeros(f), np.zeros((f, 2)), br.truth)[0],
                     "pose_p99_um": pose, "roll_p99_mrad": rl, "offset_p99_um": off})
        # ... and as the fine stage only, from our LS coarse poses
        cfg = RegistrationConfig()
        tc, co = _timed(lambda: coarse_register(frames, profile, cfg), 1)
        r0, t0 = co.roll_rad, np.c_[co.tx_mm, co.ty_mm]
        tf, (roll, t) = _timed(lambda: open3d_icp(frames, profile, r0, t0), 1)
        pose, rl, off = _errors(roll, t, br.truth)
        rows.append({"coarse": "LS-circle + LS-parabola", "fine": "open3d-icp (peer)", "coarse_s": tc,
                     "fine_s": tf, "total_s": tc + tf, "mean_iterations": float("nan"),
                     "converged_pct": float("nan"), "coarse_pose_p99_um": _errors(r0, t0, br.truth)[0],
                     "pose_p99_um": pose, "roll_p99_mrad": rl, "offset_p99_um": off})
    return rows


def live_table(br: BenchRun, chunks=(1, 8, 32)):
    """Throughput of live registration (frames pushed one by one, registered ``chunk`` at a time)."""
    from analytics.registration import register_stream

    frames = [(f, br.frames.xy[f, :br.frames.counts[f]]) for f in range(br.frames.n_frames)]
    list(register_stream(frames[:4], br.profile, chunk_frames=2))  # warm the kernels
    rows = []
    for chunk in chunks:
        t0 = time.perf_counter()
        n = sum(1 for _ in register_stream(iter(frames), br.profile, chunk_frames=chunk))
        dt = time.perf_counter() - t0
        rows.append({"chunk_frames": chunk, "frames": n, "seconds": dt, "frames_per_s": n / dt})
    return rows


# ---------------------------------------------------------------------------- whole-run ingest
def ingest_table(sizes=(833, 5000), points: int = 2000, workdir=None):
    """Wall time and peak memory of ``bore ingest`` (a fresh process each, start-up included) of
    simulated runs of each size, with the launcher refresh that follows by default (trends, alerts)
    and without it (``--no-refresh``: read, register, grid, straightness, write)."""
    import shutil
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    from sensors.simulator import save_run

    root = Path(workdir or tempfile.mkdtemp(prefix="bore-bench-"))
    profile = load_profile(default_profile_path())
    launcher = LauncherModel.build("L01", profile, seed=0)
    rows = []
    try:
        for n in sizes:
            scan = ScanConfig(n_frames=n, points_per_frame=points)
            sim = simulate_run(launcher, 300, np.random.default_rng(n), scan)
            run_dir = save_run(sim, root / f"run-{n}")
            n_points = int(sim.points["frame"].size)
            del sim
            store = root / f"store-{n}"
            base = [sys.executable, "-c", "from pipelines.cli import main; main()", "ingest", str(run_dir),
                    "--store", str(store)]
            # one untimed ingest so the numba cache is warm, as it is after installation
            subprocess.run(base, check=True, capture_output=True)
            for refresh in (True, False):
                cmd = base + ([] if refresh else ["--no-refresh"])
                rows.append(_timed_ingest(cmd, run_dir, store, n, n_points, refresh))
    finally:
        if workdir is None:
            shutil.rmtree(root, ignore_errors=True)
    return rows


def _timed_ingest(cmd, run_dir, store, n, n_points, refresh):
    """Run one ``bore ingest`` command; its wall time, peak RSS and per-stage timings.

    Linux carries a process's peak RSS across fork+exec, so a child forked from this (large) process
    would report this process's peak: it is started from a small launcher instead, which reports its
    own child's peak RSS and wall time."""
    import json
    import subprocess
    import sys

    launcher_code = ("import resource, subprocess, sys, time; t = time.perf_counter(); "
                     "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL); "
                     "print(time.perf_counter() - t, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, r.returncode)")
    out = subprocess.run([sys.executable, "-c", launcher_code, *cmd], capture_output=True, text=True, check=True)
    wall, maxrss_kb, code = out.stdout.split()
    if code != "0":
        raise RuntimeError(f"bore ingest of {run_dir} failed with exit code {code}")
    cfg = json.loads(next(store.glob("runs/*/*/*/config.json")).read_text())
    return {"frames": n, "points": n_points, "refresh": refresh, "wall_s": float(wall),
            "peak_rss_mb": int(maxrss_kb) / 1024, **cfg["timings_s"]}
