"""Registration accuracy against a known truth, shared by the tests and the benchmarks.

The issue's pose error of a frame is its offset error plus the displacement its roll error causes at
the rail, 40 mm from the bore axis: ``pose_um = offset_um + lever_mm * roll_mrad`` (mm x mrad = um).
"""
from __future__ import annotations

import numpy as np

__all__ = ["pose_errors"]


def pose_errors(roll_rad, tx_mm, ty_mm, true_roll_rad, true_tx_mm, true_ty_mm,
                lever_mm: float = 40.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame errors of estimated poses against true ones, all arrays (F,):

    ``offset_um = 1000 |t - t_true|``, ``roll_mrad = 1000 |roll - roll_true|`` and
    ``pose_um = offset_um + lever_mm * roll_mrad``. NaN poses (unregistered frames) give NaN."""
    arrays = [np.asarray(a, dtype=float) for a in (roll_rad, tx_mm, ty_mm, true_roll_rad, true_tx_mm, true_ty_mm)]
    if any(a.shape != arrays[0].shape for a in arrays) or arrays[0].ndim != 1:
        raise ValueError(f"expected six arrays of one shape (F,), got {[a.shape for a in arrays]}")
    roll, tx, ty, troll, ttx, tty = arrays
    offset_um = 1000.0 * np.hypot(tx - ttx, ty - tty)
    roll_mrad = 1000.0 * np.abs(roll - troll)
    return offset_um, roll_mrad, offset_um + lever_mm * roll_mrad
