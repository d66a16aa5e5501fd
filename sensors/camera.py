"""The trolley camera: pinhole + distortion model, Zhang calibration, and the laser-plane mapping.

Model (OpenCV conventions, pixel centres at integer coordinates):

- intrinsics ``K`` (3, 3) px and distortion ``dist`` (5,) = (k1, k2, p1, p2, k3) map a point in the
  camera frame to a pixel;
- the **laser plane** is the plane z_p = 0 of the laser-plane frame (x_p, y_p in mm). A point of the
  plane maps to the camera by ``X_cam = R_plane @ (x_p, y_p, 0) + t_plane``; to *normalized*
  (undistorted) image coordinates this is the homography of eq. 2 of the method,
  ``s [x_n, y_n, 1]^T = H [x_p, y_p, 1]^T`` with ``H = [r1 r2 t]`` (3, 3).

Pixels go to the plane by undistorting them (``cv2.undistortPoints``: distorted pixel -> normalized)
and applying ``H^-1``. Calibration: intrinsics from checkerboard views (Zhang, ``cv2.calibrateCamera``),
then ``H`` from views of a target held in the laser plane (its corners undistorted, then
``cv2.findHomography``), so ``H`` absorbs small errors of the focal length.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from analytics.errors import BoreError, DegenerateFitError, RunFormatError

CALIBRATION_FORMAT = "bore-calibration/1"


class CalibrationError(DegenerateFitError):
    """Calibration failed: too few usable views, the board not found, or a degenerate fit."""


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera and its laser plane. ``K`` (3, 3) px, ``dist`` (5,), ``H`` (3, 3) plane mm ->
    normalized coordinates, ``image_size`` (width, height) px; rms figures in px (NaN if unknown)."""

    K: np.ndarray
    dist: np.ndarray
    H: np.ndarray
    image_size: tuple[int, int]
    intrinsics_rms_px: float = float("nan")
    plane_rms_px: float = float("nan")
    n_views: int = 0
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "K", np.asarray(self.K, float).reshape(3, 3))
        object.__setattr__(self, "dist", np.asarray(self.dist, float).ravel()[:5])
        object.__setattr__(self, "H", np.asarray(self.H, float).reshape(3, 3))
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_pose(cls, K, dist, image_size, rvec, tvec, **kw) -> "CameraModel":
        """The model of a camera whose laser plane has pose (``rvec`` Rodrigues, ``tvec`` mm)."""
        import cv2

        R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3, 1))
        H = np.column_stack([R[:, 0], R[:, 1], np.asarray(tvec, float).ravel()])
        return cls(K, dist, H / H[2, 2], image_size, **kw)

    # ------------------------------------------------------------------ mappings
    def plane_to_pixel(self, xy_mm: np.ndarray) -> np.ndarray:
        """Laser-plane points (N, 2) mm -> distorted pixels (N, 2)."""
        import cv2

        xy = _as_n2(xy_mm, "xy_mm")
        h = np.column_stack([xy, np.ones(len(xy))]) @ self.H.T
        n = h[:, :2] / h[:, 2:3]
        pts3 = np.column_stack([n, np.ones(len(n))])
        px, _ = cv2.projectPoints(pts3, np.zeros(3), np.zeros(3), self.K, self.dist)
        return px.reshape(-1, 2)

    def pixel_to_normalized(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> undistorted normalized coordinates (N, 2)."""
        import cv2

        uv = _as_n2(uv, "uv")
        if len(uv) == 0:
            return np.zeros((0, 2))
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
        n = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, None, None, None, crit)
        return n.reshape(-1, 2).astype(float)

    def pixel_to_plane(self, uv: np.ndarray) -> np.ndarray:
        """Distorted pixels (N, 2) -> laser-plane points (N, 2) mm (eq. 2 inverted)."""
        n = self.pixel_to_normalized(uv)
        h = np.column_stack([n, np.ones(len(n))]) @ np.linalg.inv(self.H).T
        return h[:, :2] / h[:, 2:3]

    def mm_per_px(self, xy_mm=(0.0, 0.0)) -> float:
        """Approximate plane scale (mm per pixel) near ``xy_mm``."""
        p = np.asarray(xy_mm, float)
        uv = self.plane_to_pixel(np.array([p, p + [1.0, 0.0], p + [0.0, 1.0]]))
        return float(2.0 / (np.linalg.norm(uv[1] - uv[0]) + np.linalg.norm(uv[2] - uv[0])))

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        return {"format": CALIBRATION_FORMAT, "image_size_px": list(self.image_size),
                "camera_matrix_px": self.K.tolist(), "distortion": self.dist.tolist(),
                "plane_homography": self.H.tolist(),
                "intrinsics_rms_px": _num_or_none(self.intrinsics_rms_px),
                "plane_rms_px": _num_or_none(self.plane_rms_px), "n_views": self.n_views, **self.extra}

    @classmethod
    def from_dict(cls, doc: dict, file: str = "calibration.json") -> "CameraModel":
        if not isinstance(doc, dict) or doc.get("format") != CALIBRATION_FORMAT:
            raise RunFormatError(f"expected format {CALIBRATION_FORMAT!r}, got {doc.get('format') if isinstance(doc, dict) else doc!r}",
                                 file=file, field="format")
        shapes = {"image_size_px": (2,), "camera_matrix_px": (3, 3), "distortion": None, "plane_homography": (3, 3)}
        vals = {}
        for key, shape in shapes.items():
            if key not in doc:
                raise RunFormatError("missing", file=file, field=key)
            try:
                a = np.asarray(doc[key], float)
            except (TypeError, ValueError):
                raise RunFormatError("expected numbers", file=file, field=key) from None
            if shape is not None and a.shape != shape:
                raise RunFormatError(f"expected shape {shape}, got {a.shape}", file=file, field=key)
            if key == "distortion" and a.ndim != 1 or not np.all(np.isfinite(a)):
                raise RunFormatError("expected a list of finite numbers", file=file, field=key)
            vals[key] = a
        d = vals["distortion"]
        if d.size < 4 or d.size > 5:
            raise RunFormatError(f"expected 4 or 5 coefficients (k1, k2, p1, p2[, k3]), got {d.size}", file=file, field="distortion")
        d = np.concatenate([d, np.zeros(5 - d.size)])
        if abs(np.linalg.det(vals["plane_homography"])) < 1e-12:
            raise RunFormatError("the homography is singular", file=file, field="plane_homography")
        known = set(shapes) | {"format", "intrinsics_rms_px", "plane_rms_px", "n_views"}
        return cls(vals["camera_matrix_px"], d, vals["plane_homography"], tuple(int(v) for v in vals["image_size_px"]),
                   float(doc.get("intrinsics_rms_px") or np.nan), float(doc.get("plane_rms_px") or np.nan),
                   int(doc.get("n_views") or 0), {k: v for k, v in doc.items() if k not in known})

    def save(self, path: str | os.PathLike) -> Path:
        from storage.files import atomic_write_bytes

        p = Path(path)
        atomic_write_bytes(p, (json.dumps(self.to_dict(), indent=2) + "\n").encode())
        return p

    @classmethod
    def load(cls, path: str | os.PathLike) -> "CameraModel":
        p = Path(path)
        try:
            doc = json.loads(p.read_text())
        except OSError as exc:
            raise RunFormatError(f"cannot read: {exc.strerror or exc}", file=str(p)) from None
        except json.JSONDecodeError as exc:
            raise RunFormatError(f"not valid JSON: {exc}", file=str(p)) from None
        return cls.from_dict(doc, str(p))


def _num_or_none(v: float):
    return None if not np.isfinite(v) else float(v)


def _as_n2(a, name: str) -> np.ndarray:
    a = np.asarray(a, float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {a.shape}")
    return a


# ---------------------------------------------------------------------------- calibration
@dataclass(frozen=True)
class Board:
    """A checkerboard: ``cols`` x ``rows`` inner corners, squares of ``square_mm``."""

    cols: int = 9
    rows: int = 6
    square_mm: float = 8.0

    def object_points(self) -> np.ndarray:
        """Inner-corner positions (cols*rows, 3) mm on the board plane, in OpenCV's detection order."""
        g = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2) * self.square_mm
        return np.column_stack([g, np.zeros(len(g))]).astype(np.float32)


def find_corners(image: np.ndarray, board: Board) -> np.ndarray | None:
    """Sub-pixel inner corners (cols*rows, 2) px of ``board`` in a grey ``image``, or None."""
    import cv2

    img = _grey_u8(image)
    ok, corners = cv2.findChessboardCorners(img, (board.cols, board.rows),
                                            cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    # refinement window: about a third of the smallest corner spacing (large windows average more
    # of the edges, but must not reach the neighbouring corners)
    c = corners.reshape(board.rows, board.cols, 2)
    spacing = min(np.linalg.norm(np.diff(c, axis=0), axis=2).min(), np.linalg.norm(np.diff(c, axis=1), axis=2).min())
    half = int(np.clip(0.35 * spacing, 3, 15))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    corners = cv2.cornerSubPix(img, corners, (half, half), (-1, -1), crit)
    return corners.reshape(-1, 2).astype(float)


def _grey_u8(image: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img


@dataclass(frozen=True)
class CalibrationReport:
    """What a calibration found: the model, per-view reprojection RMS (px) and unusable views."""

    camera: CameraModel
    view_rms_px: tuple[float, ...]
    plane_view_rms_px: tuple[float, ...]
    rejected: tuple[str, ...]


def calibrate(images: Sequence[np.ndarray], plane_images: Sequence[np.ndarray], board: Board = Board(),
              plane_board: Board | None = None, plane_origin_mm: tuple[float, float] = (0.0, 0.0),
              names: Sequence[str] | None = None, plane_names: Sequence[str] | None = None,
              fix_k3: bool = True) -> CalibrationReport:
    """Zhang calibration from checkerboard ``images`` (at least 3 views with the board found), then the
    laser-plane homography H from ``plane_images`` (views of ``plane_board`` held in the laser plane,
    whose first inner corner sits at ``plane_origin_mm`` of the laser-plane frame and whose rows run
    along +x_p). Raises CalibrationError with the reason when it cannot."""
    import cv2

    plane_board = plane_board or board
    names = list(names or [f"image {i}" for i in range(len(images))])
    plane_names = list(plane_names or [f"plane image {i}" for i in range(len(plane_images))])
    rejected = []
    obj, img_pts, size = [], [], None
    for im, nm in zip(images, names):
        im = np.asarray(im)
        sz = (im.shape[1], im.shape[0])
        if size is not None and sz != size:
            raise CalibrationError(f"{nm}: image size {sz} differs from the first image's {size}")
        size = sz
        c = find_corners(im, board)
        if c is None:
            rejected.append(f"{nm}: board {board.cols}x{board.rows} not found")
            continue
        obj.append(board.object_points())
        img_pts.append(c.astype(np.float32).reshape(-1, 1, 2))
    if len(obj) < 3:
        raise CalibrationError(f"need at least 3 views with the {board.cols}x{board.rows} board found, got {len(obj)}"
                               + (f" ({'; '.join(rejected)})" if rejected else ""))
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img_pts, size, None, None, flags=flags, criteria=crit)
    view_rms = []
    for o, p, rv, tv in zip(obj, img_pts, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, rv, tv, K, dist)
        view_rms.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - p.reshape(-1, 2)) ** 2, axis=1)))))
    # laser plane: corners of the in-plane target, undistorted, against their plane coordinates
    src, dst, per_view = [], [], []
    pobj = plane_board.object_points()[:, :2].astype(float) + np.asarray(plane_origin_mm, float)
    for im, nm in zip(plane_images, plane_names):
        c = find_corners(im, plane_board)
        if c is None:
            rejected.append(f"{nm}: board {plane_board.cols}x{plane_board.rows} not found")
            continue
        src.append(pobj)
        dst.append(c)
    if not src:
        raise CalibrationError("no view of the laser-plane target: the board was not found in any plane image"
                               + (f" ({'; '.join(rejected)})" if rejected else ""))
    tmp = CameraModel(K, dist, np.eye(3), size)
    src_all = np.concatenate(src)
    dst_all = np.concatenate(dst)
    n = tmp.pixel_to_normalized(dst_all)
    H, _ = cv2.findHomography(src_all, n, 0)
    if H is None:
        raise CalibrationError("laser-plane homography: degenerate target corners")
    H = H / H[2, 2]
    cam = CameraModel(K, dist, H, size, float(rms), float("nan"), len(obj))
    for s, d in zip(src, dst):
        per_view.append(float(np.sqrt(np.mean(np.sum((cam.plane_to_pixel(s) - d) ** 2, axis=1)))))
    plane_rms = float(np.sqrt(np.mean(np.square(per_view))))
    cam = CameraModel(K, dist, H, size, float(rms), plane_rms, len(obj))
    return CalibrationReport(cam, tuple(view_rms), tuple(per_view), tuple(rejected))


def read_image(path: str | os.PathLike) -> np.ndarray:
    """A grey uint8 image from a file; RunFormatError naming the file when unreadable."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise RunFormatError("cannot read the image (missing, truncated or not an image)", file=str(path))
    return img


__all__ = ["CameraModel", "Board", "CalibrationError", "CalibrationReport", "calibrate", "find_corners",
           "read_image", "BoreError"]
