"""Acquisition: drive the trolley step by step and record a raw run (``bore-raw-run/1``).

Per frame: (step and wait until the trolley stands still), settle, capture, range, write the image and
the frame table; ``DONE`` is written only after the last frame. Any device error stops the run with
the error (the frames so far stay on disk, without ``DONE``, so the run cannot be ingested by mistake).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from analytics.errors import RunFormatError
from analytics.profile import BoreProfile

from .camera import CameraModel, read_image
from .devices.clients import STEP_MM, RangefinderClient, TrolleyClient
from .raw import RawRunWriter


class FrameSource(Protocol):
    def capture(self) -> np.ndarray: ...


IMAGE_SUFFIXES = (".pgm", ".png", ".tif", ".tiff", ".bmp", ".jpg")


class FolderCamera:
    """Replays the images of a folder (sorted by name) as a camera (for dry runs and tests)."""

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise RunFormatError("no images (" + ", ".join(IMAGE_SUFFIXES) + ") in the camera folder", file=str(self.folder))
        self._k = 0

    def capture(self) -> np.ndarray:
        if self._k >= len(self.files):
            raise RunFormatError(f"camera folder has only {len(self.files)} images", file=str(self.folder))
        img = read_image(self.files[self._k])
        self._k += 1
        return img


@dataclass(frozen=True)
class AcquireConfig:
    n_frames: int = 20
    settle_s: float = 0.2
    move_timeout_s: float = 10.0
    speed_mm_s: float = 36.0


@dataclass(frozen=True)
class FrameRecord:
    frame: int
    z_trolley_mm: float
    range_mm: float
    t_s: float
    image: np.ndarray


def acquire(trolley: TrolleyClient, rangefinder: RangefinderClient, camera: FrameSource, out_dir: str | Path,
            meta: dict, profile: BoreProfile, calibration: CameraModel, cfg: AcquireConfig = AcquireConfig(),
            on_frame: Callable[[FrameRecord], None] | None = None, overwrite: bool = False) -> Path:
    """Record ``cfg.n_frames`` frames into the raw run ``out_dir`` and return it (with ``DONE``).
    ``meta`` is the run.json content (run_id, launcher_id, shot_count, trolley, range_offset_mm...);
    ``started_at`` is filled in if absent. Device errors propagate (no ``DONE``)."""
    meta = dict(meta)
    meta.setdefault("started_at", datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
    meta.setdefault("trolley", {}).setdefault("step_mm", STEP_MM)
    writer = RawRunWriter(out_dir, meta, profile, calibration, overwrite=overwrite)
    t0 = time.monotonic()
    trolley.set_speed(cfg.speed_mm_s)
    trolley.wait_idle(cfg.move_timeout_s)
    for k in range(cfg.n_frames):
        if k:
            trolley.step()
        st = trolley.wait_idle(cfg.move_timeout_s)
        if cfg.settle_s > 0:
            time.sleep(cfg.settle_s)
        img = camera.capture()
        r = rangefinder.distance_mm()
        t = time.monotonic() - t0
        writer.add(k, img, r, t)
        if on_frame:
            on_frame(FrameRecord(k, st.pos_mm, r, t, img))
    trolley.stop()
    return writer.finish()
