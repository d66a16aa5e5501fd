"""Batching helpers: a run's points, packed frame after frame (:class:`RaggedFrames`, what a run
holds: memory scales with the points), and padded per-frame blocks (:class:`PaddedFrames`, what the
kernels take: (F, M, 2) with M the block's largest frame).

A run is processed in blocks (:func:`block_bounds`): at most ``max_frames`` frames, and only as many
as keep the padded block within twice its points (or 65,536 cells), so one 20,000-point frame among
60-point ones is padded alone instead of padding every frame of the run to 20,000.
:func:`frames_from_columns` keeps a run padded when that costs at most twice its points (the usual
run: the stages then take views, no copies) and packed otherwise."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PaddedFrames", "RaggedFrames", "block_bounds", "frames_from_columns", "pack_frames_xy", "pad_frames",
           "pad_frames_xy", "sample_points", "rotate", "apply_pose"]

#: a block is padded to at most ``max(BLOCK_SLACK x its points, BLOCK_MIN_CELLS)`` cells
BLOCK_SLACK = 2.0
BLOCK_MIN_CELLS = 1 << 16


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

    def flat(self) -> tuple[np.ndarray, np.ndarray]:
        """Every point (N, 2) mm and its frame position (N,), grouped by frame."""
        return self.xy[self.mask], np.nonzero(self.mask)[0]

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


def block_bounds(counts: np.ndarray, max_frames: int) -> list[tuple[int, int]]:
    """Consecutive blocks ``(start, stop)`` covering all frames: each of at most ``max_frames``
    frames, and ended before padding it to its largest frame would exceed
    ``max(BLOCK_SLACK * points in it, BLOCK_MIN_CELLS)`` cells (a block holds at least one frame)."""
    c = np.asarray(counts, dtype=np.int64)
    out, start, f = [], 0, c.size
    while start < f:
        seg = c[start:min(f, start + max_frames)]
        cells = np.maximum.accumulate(seg) * np.arange(1, seg.size + 1)
        over = np.flatnonzero(cells > np.maximum(BLOCK_SLACK * np.cumsum(seg), BLOCK_MIN_CELLS))
        n = max(int(over[0]) if over.size else seg.size, 1)
        out.append((start, start + n))
        start += n
    return out


@dataclass(frozen=True)
class RaggedFrames:
    """Points of F frames packed frame after frame: ``points_mm`` (N, 2) float64, frame i's points
    are ``points_mm[offsets[i]:offsets[i + 1]]``; ``counts`` (F,) int64. The same interface as
    :class:`PaddedFrames` for the stages (``n_frames``, ``counts``, ``chunk``, ``subset``), each
    block padded on demand; ``padded()`` pads the whole run (F x max points: for small runs)."""

    points_mm: np.ndarray
    offsets: np.ndarray
    counts: np.ndarray

    @property
    def n_frames(self) -> int:
        return int(self.counts.size)

    @property
    def n_points(self) -> int:
        return int(self.offsets[-1])

    def frame(self, i: int) -> np.ndarray:
        """The points (k, 2) of the frame at position ``i`` (a view)."""
        return self.points_mm[self.offsets[i]:self.offsets[i + 1]]

    def subset(self, rows: np.ndarray) -> PaddedFrames:
        """The frames at positions ``rows``, padded to their own longest frame."""
        rows = np.asarray(rows, dtype=np.int64)
        counts = self.counts[rows]
        idx = np.repeat(np.arange(rows.size), counts)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        src = np.arange(idx.size) - starts[idx] + self.offsets[rows][idx]
        return _padded(self.points_mm[src], idx, counts)

    def chunk(self, start: int, stop: int) -> PaddedFrames:
        """The frames at positions ``start`` to ``stop - 1``, padded to their own longest frame (a
        view, without a copy, when they all have the same number of points)."""
        counts = self.counts[start:stop]
        a, b = int(self.offsets[start]), int(self.offsets[stop])
        m = int(counts.max()) if counts.size else 0
        if counts.size and (counts == m).all():
            return PaddedFrames(self.points_mm[a:b].reshape(counts.size, m, 2),
                                np.ones((counts.size, m), dtype=bool), counts)
        idx = np.repeat(np.arange(counts.size), counts)
        return _padded(self.points_mm[a:b], idx, counts)

    def padded(self) -> PaddedFrames:
        """Every frame, padded to the largest (F x M x 2: mind the memory of a large run)."""
        return self.chunk(0, self.n_frames)

    @property
    def xy(self) -> np.ndarray:
        """:attr:`PaddedFrames.xy` of :meth:`padded` (for callers written for padded frames; pads the
        whole run on every access: prefer :meth:`flat` or :meth:`chunk`)."""
        return self.padded().xy

    @property
    def mask(self) -> np.ndarray:
        """:attr:`PaddedFrames.mask` of :meth:`padded` (see :attr:`xy`)."""
        return np.arange(int(self.counts.max()) if self.counts.size else 0)[None, :] < self.counts[:, None]

    def flat(self) -> tuple[np.ndarray, np.ndarray]:
        """Every point (N, 2) mm and its frame position (N,), grouped by frame (views, no padding)."""
        return self.points_mm, np.repeat(np.arange(self.n_frames), self.counts)


def _padded(points: np.ndarray, idx: np.ndarray, counts: np.ndarray) -> PaddedFrames:
    """Points (N, 2) grouped by frame, ``idx`` (N,) their block-local frame, into a padded block."""
    f = counts.size
    m = int(counts.max()) if f else 0
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    flat = np.arange(idx.size) + (idx * m - starts[idx])
    out = np.zeros((f * m, 2))
    out[flat] = points
    mask = np.arange(m)[None, :] < counts[:, None]
    return PaddedFrames(out.reshape(f, m, 2), mask, counts)


def pack_frames_xy(frame_index: np.ndarray, x: np.ndarray, y: np.ndarray, n_frames: int) -> RaggedFrames:
    """Long-format points (frame positions in [0, n_frames), coordinates of any float type) packed
    frame after frame as float64; points keep their order within a frame (points already grouped by
    frame, the usual order of a run's points, are packed without a sort)."""
    idx = np.asarray(frame_index)
    if idx.ndim != 1 or np.shape(x) != idx.shape or np.shape(y) != idx.shape:
        raise ValueError(f"expected frame_index, x and y of shape (N,), got {idx.shape}, {np.shape(x)}, {np.shape(y)}")
    if idx.size and (idx.min() < 0 or idx.max() >= n_frames):
        raise ValueError(f"frame_index must lie in [0, {n_frames}), got [{idx.min()}, {idx.max()}]")
    pts = np.empty((idx.size, 2))
    if idx.size > 1 and not (idx[1:] >= idx[:-1]).all():
        order = np.argsort(idx, kind="stable")
        idx = idx[order]
        pts[:, 0], pts[:, 1] = np.asarray(x)[order], np.asarray(y)[order]
    else:
        pts[:, 0], pts[:, 1] = x, y
    counts = np.bincount(idx, minlength=n_frames).astype(np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return RaggedFrames(pts, offsets, counts)


def frames_from_columns(frame_index: np.ndarray, x: np.ndarray, y: np.ndarray, n_frames: int,
                        counts: np.ndarray | None = None) -> "PaddedFrames | RaggedFrames":
    """Long-format points as :class:`PaddedFrames` when padding every frame to the largest costs at
    most ``max(BLOCK_SLACK x the points, BLOCK_MIN_CELLS)`` cells, else as :class:`RaggedFrames`
    (memory follows the points either way). ``counts`` (points per frame), if known, saves a count."""
    if counts is None:
        counts = np.bincount(np.asarray(frame_index), minlength=n_frames)
    m = int(counts.max()) if counts.size else 0
    if n_frames * m <= max(BLOCK_SLACK * counts.sum(), BLOCK_MIN_CELLS):
        return pad_frames_xy(frame_index, x, y, n_frames)
    return pack_frames_xy(frame_index, x, y, n_frames)


def sample_points(frames: "PaddedFrames | RaggedFrames", k: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``k`` evenly spread points of each frame: points (S, 2) mm and their frame
    positions (S,), grouped by frame."""
    counts = np.asarray(frames.counts, dtype=np.int64)
    n = np.minimum(counts, k)
    fpos = np.repeat(np.arange(counts.size), n)
    local = np.arange(fpos.size) - np.repeat(np.cumsum(n) - n, n)
    idx = (local * counts[fpos]) // np.maximum(n[fpos], 1)
    if isinstance(frames, RaggedFrames):
        return frames.points_mm[frames.offsets[fpos] + idx], fpos
    return frames.xy[fpos, idx], fpos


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
