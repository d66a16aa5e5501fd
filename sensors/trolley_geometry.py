"""The inspection trolley's default geometry, defined once (the simulator, the virtual trolley,
``bore acquire`` and the benchmarks take their defaults from here; a real run says its own in run.json)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class TrolleyGeometry:
    step_mm: float = 6.0                      # axial step between frames
    wheelbase_mm: float = 150.0               # front to rear wheel (eq. 14-15)
    reflector_to_laser_plane_mm: float = 85.0  # eq. 4: z = range + range_offset + this
    range_offset_mm: float = 12.0             # rangefinder zero to the breech datum
    z_start_mm: float = 150.0                 # first frame's axial position
    y_r_mm: float = 40.0                      # height of the measured point above the pitch axis (eq. 15)


TROLLEY = TrolleyGeometry()
