"""Accuracy budget: the attitude deviation a wheel lift causes (eq. 14-15).

When one wheel of a trolley of wheelbase L rides over a bump of height h, the trolley pitches by
``theta = arcsin(h / L)`` and a point of the laser plane at height ``y_r`` from the pitch axis is
displaced by ``delta = y_r * (1 - cos theta)``. With L = 150 mm and y_r = 40 mm the method's Table 1
gives 0.0, 8.0 and 22.2 um for h = 0, 3 and 5 mm.
"""
from __future__ import annotations

import numpy as np


def pitch_rad(lift_mm, wheelbase_mm: float) -> np.ndarray:
    """Pitch angle of the trolley for a front-wheel lift (rad)."""
    h = np.asarray(lift_mm, dtype=float)
    if wheelbase_mm <= 0:
        raise ValueError(f"wheelbase_mm must be positive, got {wheelbase_mm}")
    if np.any(np.abs(h) > wheelbase_mm):
        raise ValueError("lift_mm must not exceed the wheelbase")
    return np.arcsin(h / wheelbase_mm)


def attitude_deviation_um(lift_mm, wheelbase_mm: float = 150.0, y_r_mm: float = 40.0) -> np.ndarray:
    """Measurement deviation (um) caused by a wheel lift: ``1000 * y_r * (1 - cos(arcsin(h / L)))``."""
    return 1000.0 * y_r_mm * (1.0 - np.cos(pitch_rad(lift_mm, wheelbase_mm)))


def test_accuracy_um(*components_um) -> np.ndarray:
    """Test accuracy (eq. 29) as the root-sum-square of independent error sources (um):
    ``delta = sqrt(sum_i delta_i^2)``.

    Assumption: eq. 29 combines the error sources of the measurement (ring-laser profile accuracy,
    registration, dot-laser spot, and the attitude deviation of eq. 14-15) as independent, zero-mean
    errors, so their standard uncertainties add in quadrature. Components broadcast together.
    """
    parts = np.broadcast_arrays(*[np.asarray(c, dtype=float) for c in components_um])
    if not parts:
        raise ValueError("test_accuracy_um needs at least one error component")
    if any(np.any(p < 0) for p in parts):
        raise ValueError("error components must be non-negative (um)")
    return np.sqrt(sum(p * p for p in parts))
