"""Batching helpers: a run's long-format points as padded per-frame arrays."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PaddedFrames", "pad_frames", "pad_frames_xy", "rotate", "apply_pose"]


@dataclass(frozen=True)
class PaddedFrames:
    """Points of F frames padded to M = max points per frame.

    ``xy`` (F, M, 2) float64 mm (zeros in the padding), ``mask`` (F, M) bool, ``counts`` (F,) int.
    """

    xy: np.ndarray
    mask: np.ndarray
    counts: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.xy.shape[0])

    def subset(self, rows: np.ndarray) -> "PaddedFrames":
        """The frames at positions ``rows`` (trimmed to their own longest frame)."""
        counts = self.counts[rows]
        m = int(counts.max()) if counts.size else 0
        return PaddedFrames(self.xy[rows, :m], self.mask[rows, :m], counts)

    def chunk(self, start: int, stop: int) -> "PaddedFrames":
        """The frames at positions ``start`` to ``stop - 1`` as views, not copies (trimmed to their own
        longest frame): a run registered in one chunk is handed to the kernels without a copy."""
        counts = self.counts[start:stop]
        m = int(counts.max()) if counts.size else 0
        return PaddedFrames(self.xy[start:stop, :m], self.mask[start:stop, :m], counts)


def pad_frames(frame_index: np.ndarray, xy: np.ndarray, n_frames: int) -> PaddedFrames:
    """Scatter long-format points into padded per-frame arrays.

    ``frame_index`` (N,) int in [0, n_frames) gives each point's frame position (not its frame
    number); ``xy`` (N, 2) mm. Points keep their order within a frame.
    """
    pts = np.asarray(xy, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"expected xy (N, 2), got {pts.shape}")
    return pad_frames_xy(frame_index, pts[:, 0], pts[:, 1], n_frames)


def pad_frames_xy(frame_index: np.ndarray, x: np.ndarray, y: np.ndarray, n_frames: int) -> PaddedFrames:
    """:func:`pad_frames` from separate coordinate columns (N,) of any float type; points already
    grouped by frame (the usual order of a run's points) are scattered without a sort."""
    idx = np.asarray(frame_index)
    if idx.ndim != 1 or np.shape(x) != idx.shape or np.shape(y) != idx.shape:
        raise ValueError(f"expected frame_index, x and y of shape (N,), got {idx.shape}, {np.shape(x)}, {np.shape(y)}")
    if idx.size and (idx.min() < 0 or idx.max() >= n_frames):
        raise ValueError(f"frame_index must lie in [0, {n_frames}), got [{idx.min()}, {idx.max()}]")
    if idx.size > 1 and not (idx[1:] >= idx[:-1]).all():
        order = np.argsort(idx, kind="stable")
        idx, x, y = idx[order], np.asarray(x)[order], np.asarray(y)[order]
    counts = np.bincount(idx, minlength=n_frames)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    m = int(counts.max()) if counts.size else 0
    flat = np.arange(idx.size) + (idx * m - starts[idx])  # row-major position in the (F, M) padding
    out = np.zeros((n_frames * m, 2))
    mask = np.zeros(n_frames * m, dtype=bool)
    out[flat, 0] = x
    out[flat, 1] = y
    mask[flat] = True
    return PaddedFrames(out.reshape(n_frames, m, 2), mask.reshape(n_frames, m), counts)


def rotate(xy: np.ndarray, angle_rad: np.ndarray) -> np.ndarray:
    """Rotate (F, M, 2) points by per-frame angles (F,): ``R(a) @ p`` with R(a) = [[c, -s], [s, c]]."""
    c = np.cos(angle_rad)[:, None]
    s = np.sin(angle_rad)[:, None]
    x, y = xy[..., 0], xy[..., 1]
    return np.stack([c * x - s * y, s * x + c * y], axis=-1)


def apply_pose(xy: np.ndarray, roll_rad: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    """Laser-plane to bore frame, per frame: ``p_bore = R(roll) @ p + t``; xy (F, M, 2), t (F, 2)."""
    return rotate(xy, roll_rad) + np.asarray(t_mm)[:, None, :]
