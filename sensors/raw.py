"""Raw trolley runs (``bore-raw-run/1``): camera images, calibration and ranges, before extraction.

See ``docs/raw-run-format.md``. :func:`extract_raw_run` turns one into a ``bore-run/1`` run
(``sensors.runformat.write_run``), which is what ``bore extract`` and ``bore ingest`` do.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from analytics.errors import BoreError, RunFormatError
from analytics.profile import BoreProfile
from storage.files import atomic_write_bytes

from .camera import CameraModel, read_image
from .extraction import ExtractionConfig, extract_frame
from .inputfiles import read_json
from .runformat import RUN_FORMAT, load_profile, read_meta, write_run

RAW_FORMAT = "bore-raw-run/1"
IMAGES_DIR = "images"


IMAGE_EXT = ".pgm"  # binary 8-bit PGM: lossless and decoded ~100x faster than PNG (noise defeats compression)


def image_name(frame: int) -> str:
    return f"{frame:06d}{IMAGE_EXT}"


def is_raw_run(path: str | os.PathLike) -> bool:
    """True if ``path`` is a folder whose run.json says ``bore-raw-run/1``."""
    try:
        doc = read_json(Path(path) / "run.json", RunFormatError)  # bounded: no /dev/zero, no RecursionError
    except BoreError:
        return False
    return isinstance(doc, dict) and doc.get("format") == RAW_FORMAT


@dataclass(frozen=True)
class RawRun:
    path: Path
    meta: dict
    profile: BoreProfile
    camera: CameraModel
    frame: np.ndarray      # (F,) int
    range_mm: np.ndarray   # (F,)
    t_s: np.ndarray        # (F,), NaN if unknown
    images: tuple[Path, ...]


def read_raw_run(path: str | os.PathLike, require_done: bool = True) -> RawRun:
    """Read and validate a raw run's metadata, calibration and frame table (the images are read
    during extraction). RunFormatError naming file and field on bad input."""
    import pyarrow.parquet as pq

    d = Path(path)
    if not d.is_dir():
        raise RunFormatError("not a run directory", file=str(d))
    if require_done and not (d / "DONE").exists():
        raise RunFormatError("run is incomplete: the DONE marker is missing (it is written last)", file=str(d / "DONE"))
    file = str(d / "run.json")
    doc = read_json(d / "run.json", RunFormatError)
    if not isinstance(doc, dict) or doc.get("format") != RAW_FORMAT:
        raise RunFormatError(f"expected '{RAW_FORMAT}', got {doc.get('format') if isinstance(doc, dict) else doc!r}",
                             file=file, field="format")
    # the other fields are those of bore-run/1: validate them with its reader
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "run.json").write_text(json.dumps({**doc, "format": RUN_FORMAT}))
        try:
            read_meta(Path(tmp))
        except RunFormatError as exc:
            raise RunFormatError(exc.message, file=file, field=exc.field) from None
    prof_ref = doc.get("profile", "profile.json")
    prof_path = Path(prof_ref) if Path(prof_ref).is_absolute() else d / prof_ref
    try:
        profile = load_profile(prof_path)
    except BoreError as exc:
        raise RunFormatError(exc.message, file=exc.file, field=exc.field) from None
    cal_ref = doc.get("calibration", "calibration.json")
    if not isinstance(cal_ref, str) or not cal_ref:
        raise RunFormatError(f"expected a path to a bore-calibration/1 file, got {cal_ref!r}", file=file, field="calibration")
    camera = CameraModel.load(Path(cal_ref) if Path(cal_ref).is_absolute() else d / cal_ref)
    ffile = d / "frames.parquet"
    try:
        tab = pq.read_table(ffile)
    except Exception as exc:  # pyarrow raises several types for missing/truncated files
        raise RunFormatError(f"cannot read as Parquet: {exc}", file=str(ffile)) from None
    for col in ("frame", "range_mm"):
        if col not in tab.column_names:
            raise RunFormatError("missing column", file=str(ffile), field=col)
    import pyarrow.types as pat

    if not pat.is_integer(tab.schema.field("frame").type):
        raise RunFormatError(f"expected integers, got {tab.schema.field('frame').type}", file=str(ffile), field="frame")
    frame = tab.column("frame").to_numpy().astype(np.int64)
    if frame.size == 0:
        raise RunFormatError("no frames", file=str(ffile), field="frame")
    if frame.min() < 0 or np.unique(frame).size != frame.size:
        raise RunFormatError("expected unique non-negative frame numbers", file=str(ffile), field="frame")
    range_mm = tab.column("range_mm").to_numpy(zero_copy_only=False).astype(float)
    t_s = (tab.column("t_s").to_numpy(zero_copy_only=False).astype(float) if "t_s" in tab.column_names
           else np.full(frame.size, np.nan))
    img_dir = d / str(doc.get("images", IMAGES_DIR))
    names = (tab.column("image").to_pylist() if "image" in tab.column_names else [image_name(int(f)) for f in frame])
    images = tuple(img_dir / str(n) for n in names)
    missing = [p for p in images if not p.exists()]
    if missing:
        raise RunFormatError(f"{len(missing)} image(s) missing, first {missing[0].name}", file=str(img_dir), field="image")
    order = np.argsort(frame)
    return RawRun(d, doc, profile, camera, frame[order], range_mm[order], t_s[order], tuple(images[i] for i in order))


def extract_raw_run(raw_dir: str | os.PathLike, out_dir: str | os.PathLike,
                    cfg: ExtractionConfig = ExtractionConfig(), workers: int = 2,
                    progress: Callable[[int, int], None] | None = None) -> Path:
    """Extract every image of a raw run (stripe points and spot, in laser-plane mm) and write the
    ``bore-run/1`` run ``out_dir`` atomically (DONE last). The extraction settings are recorded in
    run.json under ``extraction``. Images are decoded and extracted by ``workers`` threads."""
    raw = read_raw_run(raw_dir)

    def one(p: Path):
        return extract_frame(read_image(p), raw.camera, cfg)

    fr, xs, ys = [], [], []
    spots = np.full((raw.frame.size, 2), np.nan)
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        for k, ex in enumerate(pool.map(one, raw.images)):
            fr.append(np.full(len(ex.xy_mm), raw.frame[k], np.int32))
            xs.append(ex.xy_mm[:, 0])
            ys.append(ex.xy_mm[:, 1])
            spots[k] = ex.spot_mm
            if progress:
                progress(k + 1, raw.frame.size)
    meta = {**raw.meta, "format": RUN_FORMAT, "profile": "profile.json",
            "extraction": {"source": str(raw.path), "config": cfg.as_dict(),
                           "intrinsics_rms_px": raw.camera.to_dict()["intrinsics_rms_px"],
                           "plane_rms_px": raw.camera.to_dict()["plane_rms_px"]}}
    for k in ("calibration", "images"):
        meta.pop(k, None)
    frames = {"frame": raw.frame.astype(np.int32), "range_mm": raw.range_mm,
              "spot_x_mm": spots[:, 0], "spot_y_mm": spots[:, 1], "t_s": raw.t_s}
    points = {"frame": np.concatenate(fr), "x_mm": np.concatenate(xs), "y_mm": np.concatenate(ys)}
    return write_run(out_dir, meta, frames, points, raw.profile,
                     {"calibration.json": (json.dumps(raw.camera.to_dict(), indent=2) + "\n").encode()})


class RawRunWriter:
    """Writes a raw run frame by frame (what ``bore acquire`` does): run.json, profile.json and
    calibration.json first, one image per frame as it is captured, frames.parquet rewritten atomically
    after every frame, and ``DONE`` only by :meth:`finish`. An interrupted acquisition leaves a
    readable but incomplete run (no DONE), which ingest refuses."""

    def __init__(self, out_dir: str | os.PathLike, meta: dict, profile: BoreProfile, camera: CameraModel,
                 overwrite: bool = False):
        self.path = Path(out_dir)
        if self.path.exists() and any(self.path.iterdir()):
            if not overwrite:
                raise RunFormatError("already exists and is not empty (choose another folder)", file=str(self.path))
            shutil.rmtree(self.path)
        (self.path / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
        self.meta = {**meta, "format": RAW_FORMAT, "profile": "profile.json", "calibration": "calibration.json",
                     "images": IMAGES_DIR}
        atomic_write_bytes(self.path / "profile.json", (json.dumps(profile.to_dict(), indent=2) + "\n").encode())
        camera.save(self.path / "calibration.json")
        atomic_write_bytes(self.path / "run.json", (json.dumps(self.meta, indent=2) + "\n").encode())
        self.frame: list[int] = []
        self.range_mm: list[float] = []
        self.t_s: list[float] = []

    def add(self, frame: int, image: np.ndarray, range_mm: float, t_s: float) -> None:
        import cv2

        img = np.asarray(image)
        if img.ndim != 2 or img.dtype != np.uint8:
            raise ValueError(f"image must be grey uint8 with shape (H, W), got {img.dtype} {img.shape}")
        ok, buf = cv2.imencode(IMAGE_EXT, img)
        if not ok:
            raise RunFormatError("cannot encode the image", file=str(self.path / IMAGES_DIR / image_name(frame)))
        atomic_write_bytes(self.path / IMAGES_DIR / image_name(frame), buf.tobytes())
        self.frame.append(int(frame))
        self.range_mm.append(float(range_mm))
        self.t_s.append(float(t_s))
        self._write_frames()

    def _write_frames(self) -> None:
        import io

        import pyarrow as pa
        import pyarrow.parquet as pq

        tab = pa.table({"frame": pa.array(self.frame, pa.int32()), "range_mm": pa.array(self.range_mm, pa.float64()),
                        "t_s": pa.array(self.t_s, pa.float64()),
                        "image": pa.array([image_name(f) for f in self.frame], pa.string())})
        sink = io.BytesIO()
        pq.write_table(tab, sink)
        atomic_write_bytes(self.path / "frames.parquet", sink.getvalue())

    def finish(self) -> Path:
        if not self.frame:
            raise RunFormatError("no frames were captured", file=str(self.path))
        atomic_write_bytes(self.path / "DONE", b"")
        return self.path


def write_raw_run(out_dir, meta: dict, profile: BoreProfile, camera: CameraModel,
                  frames: Iterable[tuple[int, np.ndarray, float, float]]) -> Path:
    """Write a complete raw run from (frame, image, range_mm, t_s) tuples."""
    w = RawRunWriter(out_dir, meta, profile, camera, overwrite=True)
    for f, img, r, t in frames:
        w.add(f, img, r, t)
    return w.finish()
