"""Orchestration of the trolley-side commands (``bore calibrate``, ``extract``, ``acquire``,
``simulate-trolley``): thin glue between files, devices and ``sensors/``."""
from __future__ import annotations

import json
import shutil
import tempfile
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Callable
from urllib.parse import urlsplit

import cv2
import numpy as np

from analytics.errors import BoreError, ConfigError
from analytics.registration import register_frame
from sensors.acquire import AcquireConfig, FolderCamera, acquire
from sensors.camera import Board, CameraModel, calibrate, read_image
from sensors.devices.clients import RangefinderClient, TrolleyClient, TurntableClient
from sensors.devices.virtual import Faults, start_virtual_system
from sensors.extraction import extract_frame
from sensors.raw import write_raw_run
from sensors.render import (RenderConfig, calibration_views, default_camera, plane_target_pose, render_checkerboard,
                            render_run_frames)
from sensors.runformat import default_profile_path, load_profile, run_id_for
from sensors.simulator import LauncherModel, ScanConfig, save_run, simulate_run
from sensors.trolley_geometry import TROLLEY


def parse_board(text: str, square_mm: float):
    try:
        c, r = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ConfigError(f"expected inner corners as COLSxROWS such as 9x6, got {text!r}", field="--board") from None
    if c < 2 or r < 2 or square_mm <= 0:
        raise ConfigError("a board needs at least 2x2 inner corners and a positive square size", field="--board")
    return Board(c, r, float(square_mm))


def calibrate_files(images: list[Path], plane_images: list[Path], board, plane_origin_mm):
    return calibrate([read_image(p) for p in images], [read_image(p) for p in plane_images], board,
                     plane_origin_mm=plane_origin_mm, names=[str(p) for p in images],
                     plane_names=[str(p) for p in plane_images])


def simulate_boards(out: Path, n_views: int = 12, seed: int = 0) -> dict:
    """Rendered checkerboard views and two laser-plane target views of the virtual camera, with the
    true camera in ``truth.json``."""
    out.mkdir(parents=True, exist_ok=True)
    cam, board = default_camera(), Board()
    rng = np.random.default_rng(seed)
    files = []
    for i, (rv, tv) in enumerate(calibration_views(n_views, seed)):
        p = out / f"board-{i:02d}.png"
        cv2.imwrite(str(p), render_checkerboard(cam, board, rv, tv, noise=1.0, rng=rng))
        files.append(p)
    origin = (-32.0, -20.0)
    plane = out / "plane-00.png"
    cv2.imwrite(str(plane), render_checkerboard(cam, board, *plane_target_pose(cam, board, origin), noise=1.0, rng=rng))
    (out / "truth.json").write_text(json.dumps({**cam.to_dict(), "plane_origin_mm": origin}, indent=2) + "\n")
    return {"boards": files, "plane": [plane], "origin": origin, "camera": cam}


def simulate_trolley_run(out: Path, launcher: str = "L01", shots: int = 600, frames: int = 20, seed: int = 0,
                         step_mm: float = 6.0, render_cfg=None) -> Path:
    """A raw run of the virtual trolley (rendered frames of a simulated bore), with its truth as the
    simulator's ``truth/`` files."""
    prof = load_profile(default_profile_path())
    model = LauncherModel.build(launcher, prof, seed=seed, bore_length_mm=2000.0)
    sim = simulate_run(model, shots, np.random.default_rng([seed, shots]),
                       ScanConfig(n_frames=frames, points_per_frame=100, step_mm=step_mm))
    cam = default_camera()
    rng = np.random.default_rng([seed, shots, 1])
    gen = ((r, img, sim.frames["range_mm"][r], sim.frames["t_s"][r])
           for r, img in render_run_frames(sim, cam, rng, render_cfg or RenderConfig()))
    path = write_raw_run(out / run_id_for(launcher, shots), sim.meta, prof, cam, gen)
    _write_truth(sim, path)
    return path


def _write_truth(sim, path: Path) -> None:
    """The simulator's truth files beside a raw run (readers ignore ``truth/``)."""
    with tempfile.TemporaryDirectory() as tmp:
        d = save_run(sim, Path(tmp) / "r")
        shutil.copytree(d / "truth", path / "truth", dirs_exist_ok=True)


# ---------------------------------------------------------------------------- acquisition
@dataclass
class Ports:
    trolley: str
    rangefinder: str
    camera: str
    turntable: str | None


def acquisition_meta(launcher_id: str, shot_count: int, run_id: str | None = None, virtual: bool = False) -> dict:
    """run.json of a raw run about to be recorded: ids and the trolley's default geometry."""
    return {"format": "bore-raw-run/1", "run_id": run_id or run_id_for(launcher_id, shot_count),
            "launcher_id": launcher_id, "shot_count": shot_count,
            "trolley": {"id": "T-VIRTUAL" if virtual else "T1", "wheelbase_mm": TROLLEY.wheelbase_mm,
                        "step_mm": TROLLEY.step_mm, "reflector_to_laser_plane_mm": TROLLEY.reflector_to_laser_plane_mm},
            "range_offset_mm": TROLLEY.range_offset_mm, "notes": "bore acquire"}


def _faults(url: str):
    q = urlsplit(url).query
    opts = dict(item.partition("=")[::2] for item in q.split("&") if item)
    ts = float(opts.pop("time_scale", 1.0))
    try:
        return Faults.parse("&".join(f"{k}={v}" for k, v in opts.items())), ts
    except ValueError as exc:
        raise ConfigError(f"{url}: {exc}") from None


def run_acquisition(ports: Ports, out: Path, meta: dict, n_frames: int, settle_s: float, timeout_s: float,
                    retries: int, calibration: Path | None, profile_path: Path | None, seed: int = 0,
                    on_frame: Callable | None = None, overwrite: bool = False):
    """Open the devices (starting in-process virtual ones for ``sim://`` ports; a query such as
    ``sim://?silent_after=12&corrupt_at=3&time_scale=10`` injects faults / speeds up the clock),
    record the run and return (path, virtual system or None, per-device retry counts)."""
    with ExitStack() as stack:
        system = None
        urls = [ports.trolley, ports.rangefinder, ports.camera, ports.turntable or ""]
        if any(u.startswith("sim://") for u in urls):
            tf, ts1 = _faults(ports.trolley) if ports.trolley.startswith("sim://") else (None, 1.0)
            rf, ts2 = _faults(ports.rangefinder) if ports.rangefinder.startswith("sim://") else (None, 1.0)
            system = start_virtual_system(meta["launcher_id"], meta["shot_count"], n_frames, seed,
                                          max(ts1, ts2), tf, rf)
            stack.callback(system.close)
            if not calibration:
                calibration_model = system.camera.camera
        t_url = system.trolley.url if ports.trolley.startswith("sim://") else ports.trolley
        r_url = system.rangefinder.url if ports.rangefinder.startswith("sim://") else ports.rangefinder
        trolley = stack.enter_context(TrolleyClient(t_url, timeout_s, retries))
        trolley.port = ports.trolley if ports.trolley.startswith("sim://") else t_url
        rangefinder = stack.enter_context(RangefinderClient(r_url, timeout_s, retries))
        rangefinder.port = ports.rangefinder if ports.rangefinder.startswith("sim://") else r_url
        if ports.turntable:
            tt_url = system.turntable.url if ports.turntable.startswith("sim://") else ports.turntable
            tt = stack.enter_context(TurntableClient(tt_url, timeout_s, retries))
            tt.home()
        if ports.camera.startswith("sim://"):
            if system is None:
                raise ConfigError("camera sim:// needs the virtual trolley (sim:// ports)", field="--camera")
            cam_src = system.camera
        else:
            p = Path(ports.camera)
            if not p.is_dir():
                raise ConfigError(f"camera source must be sim:// or a folder of images, got {ports.camera!r}", field="--camera")
            cam_src = FolderCamera(p)
        if calibration:
            calibration_model = CameraModel.load(calibration)
        elif system is None:
            raise ConfigError("a calibration file is needed for a real camera (bore calibrate ... --out FILE)",
                              field="--calibration")
        if system is not None:
            meta = {**meta, "range_offset_mm": system.world.range_offset_mm,
                    "trolley": {**meta.get("trolley", {}),
                                "reflector_to_laser_plane_mm": system.world.reflector_to_laser_plane_mm}}
        profile = load_profile(profile_path or default_profile_path())
        cfg = AcquireConfig(n_frames=n_frames, settle_s=settle_s)
        path = acquire(trolley, rangefinder, cam_src, out, meta, profile, calibration_model, cfg,
                       on_frame=on_frame, overwrite=overwrite)
        if system is not None:
            _write_truth(system.world.sim, path)
        return path, {"trolley": trolley.retried, "rangefinder": rangefinder.retried}


def preview(image: np.ndarray, camera, profile) -> dict:
    """Live numbers of one frame: extracted points and the registration (register_frame)."""
    ex = extract_frame(image, camera)
    out = {"points": len(ex.xy_mm), "spot_x_mm": float(ex.spot_mm[0]), "spot_y_mm": float(ex.spot_mm[1])}
    try:
        reg = register_frame(ex.xy_mm, profile)
        out.update(rms_um=float(reg.rms_um[0]), roll_mrad=1000 * float(reg.roll_rad[0]),
                   tx_mm=float(reg.tx_mm[0]), ty_mm=float(reg.ty_mm[0]))
    except (BoreError, ValueError) as exc:
        out["error"] = str(exc)
    return out
