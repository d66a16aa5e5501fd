"""Axial position (eq. 4) and bore straightness (eq. 8).

The dot laser's beam is the straight reference. Its spot on the trolley's reflector, registered by
the frame's pose, ``(x_rp, y_rp) = R(roll) @ spot + t``, is the beam's position relative to the local
bore centre. Straightness is the deviation of the bore centre line from the chord joining the first
and last profile centres (eq. 8)::

    side_um[n] = 1000 * ((x_rp[N] - x_rp[1]) * (z[n] - z[1]) / (z[N] - z[1]) - (x_rp[n] - x_rp[1]))

and ``arch_um`` likewise with y; positive towards +x (side) and +y (arch). Frames without a spot
or a pose are NaN, and the chord joins the first and last frames that have both.

**The chord's ends** (eq. 8a). Eq. 8 reads the first and last profile centres ``c[1]``, ``c[N]`` off
one frame each, so the noise of those two spots moves every frame's figure at once: at mid-bore by
``(e_1 + e_N) / 2``, a shift shared by the whole run. With ``StraightnessConfig.end_frames = k > 1``
each end centre is instead the least-squares line through the first (last) ``k`` valid frames,
evaluated at ``z[1]`` (``z[N]``)::

    c_hat[1] = sum_i w_i c[i],  w_i = 1/k + (z[1] - zbar)(z[i] - zbar) / sum_j (z[j] - zbar)^2

which divides the ends' noise variance by ``k / 4`` or more (``(4k - 2) / (k (k + 1))`` of it for an
even spacing) while the bore's own curvature over ``k`` frames stays far below a micrometre (a bow of
0.4 mm over 3 m sags 0.14 um over 50 mm, and the line's end misses it by 0.09 um). ``k = 1`` is eq. 8 exactly. The figure is still the
deviation from the chord joining the first and last profile centres, with those two centres measured
better. The chosen ``k = 11`` follows from that noise model; the family's figures with it are in
``docs/accuracy.md``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ConfigError, DegenerateFitError


@dataclass(frozen=True)
class StraightnessConfig:
    """Eq. 8a: ``end_frames`` valid frames at each end of the run whose least-squares line gives the
    chord's end centre (1: eq. 8, the single first and last frames)."""

    end_frames: int = 11

    def __post_init__(self):
        k = self.end_frames
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 1000:
            raise ConfigError(f"expected a whole number of frames 1-1000, got {k!r}", field="straightness.end_frames")


@dataclass(frozen=True)
class Chord:
    """Where the chord of eq. 8a comes from, for ``F`` frames: ``a``, ``b`` the first and last valid
    frames; ``ia``, ``ib`` (k,) the frames whose line gives each end and ``wa``, ``wb`` (k,) their
    weights (``c_hat[a] = wa @ c[ia]``); ``lam`` (F,) = ``(z - z[a]) / (z[b] - z[a])``."""

    a: int
    b: int
    ia: np.ndarray
    wa: np.ndarray
    ib: np.ndarray
    wb: np.ndarray
    lam: np.ndarray


def _end_weights(z: np.ndarray, idx: np.ndarray, z0: float) -> np.ndarray:
    """Weights (k,) of the least-squares line through ``(z[idx], c[idx])`` evaluated at ``z0``; the
    mean's when the frames share one z."""
    zi = z[idx]
    d = zi - zi.mean()
    ss = float((d ** 2).sum())
    w = np.full(idx.size, 1.0 / idx.size)
    return w + (z0 - zi.mean()) * d / ss if ss > 0 else w


def chord(z_mm: np.ndarray, valid: np.ndarray, end_frames: int = 1) -> Chord:
    """The chord of eq. 8a over the frames ``valid`` (F,) bool, ordered by z (F,) mm.

    Raises DegenerateFitError when fewer than two frames are valid or the chord has no length."""
    z = np.asarray(z_mm, dtype=float)
    ok = np.flatnonzero(np.asarray(valid, bool))
    if ok.size < 2:
        raise DegenerateFitError(f"straightness needs at least 2 frames with a spot and a pose, got {ok.size}")
    a, b = int(ok[0]), int(ok[-1])
    if z[b] == z[a]:
        raise DegenerateFitError("straightness chord has zero length: first and last valid frames share z")
    k = max(1, min(int(end_frames), ok.size // 2))
    ia, ib = ok[:k], ok[-k:]
    return Chord(a, b, ia, _end_weights(z, ia, z[a]), ib, _end_weights(z, ib, z[b]), (z - z[a]) / (z[b] - z[a]))


@dataclass(frozen=True)
class Straightness:
    """Per-frame straightness (all (F,)): ``z_mm``, registered spot ``x_rp_mm``, ``y_rp_mm``,
    ``side_um`` (u_n), ``arch_um`` (v_n); NaN where the spot or the pose is missing; ``side_u95_um``,
    ``arch_u95_um`` their 95 % uncertainty from the poses' (:func:`analytics.uncertainty.straightness_u95`;
    NaN when the registration states none)."""

    z_mm: np.ndarray
    x_rp_mm: np.ndarray
    y_rp_mm: np.ndarray
    side_um: np.ndarray
    arch_um: np.ndarray
    side_u95_um: np.ndarray = None
    arch_u95_um: np.ndarray = None

    def __post_init__(self):
        for name in ("side_u95_um", "arch_u95_um"):
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.full(np.shape(self.z_mm)[0], np.nan))


def axial_z_mm(range_mm, range_offset_mm: float, reflector_to_laser_plane_mm: float) -> np.ndarray:
    """Axial coordinate of each frame, eq. 4: ``z = range + range_offset + reflector_to_laser_plane``."""
    return np.asarray(range_mm, dtype=float) + range_offset_mm + reflector_to_laser_plane_mm


def eq8_um(z_mm: np.ndarray, c_rp_mm: np.ndarray, end_frames: int = 1) -> np.ndarray:
    """Eq. 8 (``end_frames = 1``) or 8a for one axis: z (F,) mm and registered spot coordinate (F,) mm
    -> (F,) um.

    Raises DegenerateFitError when fewer than two frames are valid or the chord has no length."""
    z = np.asarray(z_mm, dtype=float)
    c = np.asarray(c_rp_mm, dtype=float)
    if z.shape != c.shape or z.ndim != 1:
        raise ValueError(f"z_mm and c_rp_mm must both have shape (F,), got {z.shape} and {c.shape}")
    ch = chord(z, np.isfinite(z) & np.isfinite(c), end_frames)
    ca, cb = float(ch.wa @ c[ch.ia]), float(ch.wb @ c[ch.ib])
    return 1000.0 * (ca + (cb - ca) * ch.lam - c)


def chord_deviation_um(z_mm: np.ndarray, centre_mm: np.ndarray) -> np.ndarray:
    """Deviation (um) of a centre line from the chord through its first and last points.

    Equal to :func:`eq8_um` of the registered spot, which is the beam's position relative to the
    bore centre (``x_rp = beam - centre``)."""
    return eq8_um(z_mm, -np.asarray(centre_mm, dtype=float))


def straightness(z_mm, spot_xy_mm, roll_rad, t_mm, pose_uncertainty=None,
                 config: StraightnessConfig = StraightnessConfig()) -> Straightness:
    """Straightness of a run (eq. 8a, ``config.end_frames`` at each end) from z (F,), spots (F, 2) mm
    in the laser-plane frame, and the frames' poses roll (F,), t (F, 2); ``pose_uncertainty`` (an
    :class:`analytics.uncertainty.PoseUncertainty`, optional) gives ``side_u95_um``/``arch_u95_um``."""
    z = np.asarray(z_mm, dtype=float)
    spot = np.asarray(spot_xy_mm, dtype=float)
    roll = np.asarray(roll_rad, dtype=float)
    t = np.asarray(t_mm, dtype=float)
    f = z.shape[0]
    if spot.shape != (f, 2) or roll.shape != (f,) or t.shape != (f, 2):
        raise ValueError(f"expected z (F,), spot (F, 2), roll (F,), t (F, 2) with F={f}; got "
                         f"{spot.shape}, {roll.shape}, {t.shape}")
    c, s = np.cos(roll), np.sin(roll)
    x_rp = c * spot[:, 0] - s * spot[:, 1] + t[:, 0]
    y_rp = s * spot[:, 0] + c * spot[:, 1] + t[:, 1]
    from .uncertainty import straightness_u95

    k = config.end_frames
    su, au = straightness_u95(z, spot, roll, t, pose_uncertainty, k)
    return Straightness(z, x_rp, y_rp, eq8_um(z, x_rp, k), eq8_um(z, y_rp, k), su, au)
