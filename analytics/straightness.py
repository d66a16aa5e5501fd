"""Axial position (eq. 4) and bore straightness (eq. 8).

The dot laser's beam is the straight reference. Its spot on the trolley's reflector, registered by
the frame's pose, ``(x_rp, y_rp) = R(roll) @ spot + t``, is the beam's position relative to the local
bore centre. Straightness is the deviation of the bore centre line from the chord joining the first
and last profile centres (eq. 8)::

    side_um[n] = 1000 * ((x_rp[N] - x_rp[1]) * (z[n] - z[1]) / (z[N] - z[1]) - (x_rp[n] - x_rp[1]))

and ``arch_um`` likewise with y; positive towards +x (side) and +y (arch). Frames without a spot
or a pose are NaN, and the chord joins the first and last frames that have both.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import DegenerateFitError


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


def eq8_um(z_mm: np.ndarray, c_rp_mm: np.ndarray) -> np.ndarray:
    """Eq. 8 for one axis: z (F,) mm and registered spot coordinate (F,) mm -> (F,) um.

    Raises DegenerateFitError when fewer than two frames are valid or the chord has no length."""
    z = np.asarray(z_mm, dtype=float)
    c = np.asarray(c_rp_mm, dtype=float)
    if z.shape != c.shape or z.ndim != 1:
        raise ValueError(f"z_mm and c_rp_mm must both have shape (F,), got {z.shape} and {c.shape}")
    ok = np.flatnonzero(np.isfinite(z) & np.isfinite(c))
    if ok.size < 2:
        raise DegenerateFitError(f"straightness needs at least 2 frames with a spot and a pose, got {ok.size}")
    a, b = ok[0], ok[-1]
    if z[b] == z[a]:
        raise DegenerateFitError("straightness chord has zero length: first and last valid frames share z")
    return 1000.0 * ((c[b] - c[a]) * (z - z[a]) / (z[b] - z[a]) - (c - c[a]))


def chord_deviation_um(z_mm: np.ndarray, centre_mm: np.ndarray) -> np.ndarray:
    """Deviation (um) of a centre line from the chord through its first and last points.

    Equal to :func:`eq8_um` of the registered spot, which is the beam's position relative to the
    bore centre (``x_rp = beam - centre``)."""
    return eq8_um(z_mm, -np.asarray(centre_mm, dtype=float))


def straightness(z_mm, spot_xy_mm, roll_rad, t_mm, pose_uncertainty=None) -> Straightness:
    """Straightness of a run (eq. 8) from z (F,), spots (F, 2) mm in the laser-plane frame, and the
    frames' poses roll (F,), t (F, 2); ``pose_uncertainty`` (an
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

    su, au = straightness_u95(z, spot, roll, t, pose_uncertainty)
    return Straightness(z, x_rp, y_rp, eq8_um(z, x_rp), eq8_um(z, y_rp), su, au)
