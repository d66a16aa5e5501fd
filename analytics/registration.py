"""Registration of measured profiles to the design profile (the method's section 3): the whole
pipeline, coarse then fine, over a run, a list of points, one frame or a live stream.

A pose maps the laser-plane frame to the bore frame, ``p_bore = R(roll) @ p_plane + t``.

* **Coarse** (:mod:`analytics.coarse`, eq. 16-21): roll from LS circle fits of the two rails, offset
  from LS parabola fits (or the RANSAC rows of the method's Table 2), two passes.
* **Fine** (:mod:`analytics.fine`, eq. 22-28): trimmed ICP from the coarse pose; point-to-line
  Gauss-Newton by default, the method's point-to-point TrICP, or plain ICP; stopping rules there.
* **Refine** (:mod:`analytics.refine`, ``config.refine``): a robust fit of the pose together with each
  rail's wear (zero at the rail edges), so that wear is not read as an offset (issue 12).

Settings and results (:class:`RegistrationConfig`, :class:`RegistrationResult`,
:class:`CoarseResult`) live in :mod:`analytics.registration_types` and are re-exported here, with
the stages, so that callers import everything about registration from this module.

Everything is batched over frames: padded (F, M, 2) arrays, no loop over points; frames are
processed in blocks of at most ``chunk_frames`` (:func:`analytics.frames.block_bounds`), each padded to
its own largest frame, so memory is bounded by the run's points, not by its largest frame times its
frames.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._kernels import PARALLEL_MIN_FRAMES
from .coarse import coarse_register, coarse_register_reference, fit_circles, fit_parabolas
from .errors import DegenerateFitError
from .fine import fine_register, fine_register_reference
from .frames import PaddedFrames, RaggedFrames, block_bounds, pad_frames
from .profile import BoreProfile
from .refine import refine_register, refine_register_reference
from .registration_types import (COARSE_METHODS, METHODS, STATUS_NOT_CONVERGED, STATUS_OK, CoarseResult,
                                 RegistrationConfig, RegistrationResult)

__all__ = ["RegistrationConfig", "RegistrationResult", "CoarseResult", "FramePose", "METHODS", "COARSE_METHODS",
           "STATUS_OK", "STATUS_NOT_CONVERGED", "PARALLEL_MIN_FRAMES", "register_frames", "register_points",
           "register_frame", "register_stream", "coarse_register", "coarse_register_reference", "fine_register",
           "fine_register_reference", "refine_register", "refine_register_reference", "fit_circles", "fit_parabolas"]


def register_frames(frames: PaddedFrames | RaggedFrames, profile: BoreProfile,
                    config: RegistrationConfig = RegistrationConfig(),
                    rng: np.random.Generator | None = None) -> RegistrationResult:
    """Coarse then fine registration of every frame, in blocks of at most ``config.chunk_frames``
    frames (:func:`analytics.frames.block_bounds`: a block is padded to its own largest frame).

    ``rng`` is used only by the RANSAC coarse variants."""
    f = frames.n_frames
    out = {k: np.full(f, np.nan) for k in ("roll", "tx", "ty", "rms", "croll", "ctx", "cty")}
    iters = np.zeros(f, dtype=np.int64)
    conv = np.zeros(f, dtype=bool)
    status = np.full(f, STATUS_OK, dtype=object)
    coarse_ok = np.zeros(f, dtype=bool)
    for start, stop in block_bounds(frames.counts, config.chunk_frames):
        rows = np.arange(start, stop)
        sub = frames.chunk(start, stop)
        if config.coarse != "none":
            co = coarse_register(sub, profile, config, rng)
            roll0, t0 = co.roll_rad, np.stack([co.tx_mm, co.ty_mm], axis=1)
            coarse_ok[rows] = co.ok
        else:
            roll0, t0 = np.zeros(rows.size), np.zeros((rows.size, 2))
        roll, t, rms, it, cv = fine_register(sub, profile, roll0, t0, config)
        if config.refined:
            roll, t, rms, _ = refine_register(sub, profile, roll, t, config)
        out["roll"][rows], out["tx"][rows], out["ty"][rows] = roll, t[:, 0], t[:, 1]
        out["croll"][rows], out["ctx"][rows], out["cty"][rows] = roll0, t0[:, 0], t0[:, 1]
        out["rms"][rows] = rms
        iters[rows], conv[rows] = it, cv
    too_few = frames.counts < 3
    for k in ("roll", "tx", "ty", "rms"):
        out[k][too_few] = np.nan
    status[too_few] = "fewer than 3 points"
    status[~too_few & ~conv] = STATUS_NOT_CONVERGED
    return RegistrationResult(out["roll"], out["tx"], out["ty"], out["rms"], iters, conv,
                              out["croll"], out["ctx"], out["cty"], coarse_ok, status)


def register_points(frame_index: np.ndarray, xy: np.ndarray, n_frames: int, profile: BoreProfile,
                    config: RegistrationConfig = RegistrationConfig()) -> RegistrationResult:
    """Register long-format points: ``frame_index`` (N,) positions in [0, n_frames), ``xy`` (N, 2) mm."""
    return register_frames(pad_frames(frame_index, xy, n_frames), profile, config)


def register_frame(xy: np.ndarray, profile: BoreProfile,
                   config: RegistrationConfig = RegistrationConfig()) -> RegistrationResult:
    """Register a single profile ``xy`` (M, 2) mm; raises DegenerateFitError if it cannot be."""
    pts = np.asarray(xy, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"xy must have shape (M, 2), got {pts.shape}")
    res = register_points(np.zeros(len(pts), dtype=np.int64), pts, 1, profile, config)
    if not res.registered[0]:
        raise DegenerateFitError(f"frame cannot be registered: {res.status[0]}")
    return res


@dataclass(frozen=True)
class FramePose:
    """The registration of one frame, as :func:`register_stream` yields it."""

    key: object
    roll_rad: float
    tx_mm: float
    ty_mm: float
    rms_um: float
    iterations: int
    converged: bool
    status: str


def register_stream(frames, profile: BoreProfile, config: RegistrationConfig = RegistrationConfig(),
                    chunk_frames: int = 32):
    """Live registration: register frames as they arrive.

    ``frames`` is any iterable of ``(key, xy)`` with ``xy`` (M, 2) laser-plane mm (the key is passed
    through: a frame number, a timestamp). Frames are batched ``chunk_frames`` at a time (the last,
    partial chunk when the iterable ends), so memory is bounded by a chunk, not by the run, and one
    :class:`FramePose` is yielded per frame, in order, as soon as its chunk is registered. A
    trolley capturing at 6 frames/s and ``chunk_frames=1`` gets each pose back within one kernel call.
    """
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
    keys: list = []
    pts: list[np.ndarray] = []

    def flush():
        counts = np.array([p.shape[0] for p in pts])
        idx = np.repeat(np.arange(len(pts)), counts)
        res = register_points(idx, np.concatenate(pts) if pts else np.zeros((0, 2)), len(pts), profile, config)
        for i, key in enumerate(keys):
            yield FramePose(key, float(res.roll_rad[i]), float(res.tx_mm[i]), float(res.ty_mm[i]),
                            float(res.rms_um[i]), int(res.iterations[i]), bool(res.converged[i]), str(res.status[i]))
        keys.clear()
        pts.clear()

    for key, xy in frames:
        p = np.asarray(xy, dtype=float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise ValueError(f"frame {key!r}: xy must have shape (M, 2), got {p.shape}")
        keys.append(key)
        pts.append(p[np.isfinite(p).all(axis=1)])
        if len(keys) >= chunk_frames:
            yield from flush()
    if keys:
        yield from flush()
