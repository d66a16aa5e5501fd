"""The kernels' interface: named columns of their float64 tables and their mode codes (no numba).

Segment table, one row per design-contour segment (mm, rad), built by :func:`segment_table`:

======================  =====================================================================
``KIND``                ``KIND_LINE`` (0) or ``KIND_ARC`` (1)
``S0``, ``LENGTH``      contour coordinate of the segment start, segment length
``AX AY DX DY``         line: start point and unit direction
``CX CY RADIUS``        arc: centre and radius (same columns as ``AX AY DX``)
``THETA0 SIGN SPAN``    arc: start angle, +1 counter-clockwise / -1 clockwise, |sweep|
``START_X .. END_Y``    start and end points
``START_NX .. END_NY``  pseudo-normals of the start and end vertices (for signs at a vertex)
``MID_X MID_Y``         arc: unit direction from the centre to the arc's middle
``COS_HALF_SPAN``       arc: cos(span / 2); u is on the arc iff u . mid >= cos(span / 2)
======================  =====================================================================

Rail table, two rows (upper, lower rail), built by :func:`rail_row`: design circle ``RAIL_CX
RAIL_CY RAIL_R``, apex ``APEX_X APEX_Y``, apex tangent and outward normal ``TANGENT_X .. NORMAL_Y``,
window half-width ``WINDOW`` and the design parabola vertex ``VERTEX_XI VERTEX_ETA`` (eq. 19-21).
"""
from __future__ import annotations

import numpy as np

__all__ = ["KIND", "S0", "LENGTH", "AX", "AY", "DX", "DY", "CX", "CY", "RADIUS", "THETA0", "SIGN", "SPAN", "START_X",
           "START_Y", "END_X", "END_Y", "START_NX", "START_NY", "END_NX", "END_NY", "MID_X", "MID_Y", "COS_HALF_SPAN",
           "TABLE_WIDTH", "KIND_LINE", "KIND_ARC", "RAIL_CX", "RAIL_CY", "RAIL_R", "APEX_X", "APEX_Y", "TANGENT_X",
           "TANGENT_Y", "NORMAL_X", "NORMAL_Y", "WINDOW", "VERTEX_XI", "VERTEX_ETA", "RAIL_WIDTH", "COARSE_NONE",
           "LS_CIRCLE", "RANSAC_CIRCLE", "RANSAC_CIRCLE_LS_PARABOLA", "RANSAC_CIRCLE_RANSAC_PARABOLA",
           "LS_CIRCLE_LS_PARABOLA", "COARSE_MODES", "FINE_P2P", "FINE_P2L", "segment_table", "rail_row"]

# ---------------------------------------------------------------- segment table columns
KIND, S0, LENGTH = 0, 1, 2
AX, AY, DX, DY = 3, 4, 5, 6
CX, CY, RADIUS, THETA0, SIGN, SPAN = 3, 4, 5, 6, 7, 8
START_X, START_Y, END_X, END_Y = 9, 10, 11, 12
START_NX, START_NY, END_NX, END_NY = 13, 14, 15, 16
MID_X, MID_Y, COS_HALF_SPAN = 17, 18, 19
TABLE_WIDTH = 20
KIND_LINE, KIND_ARC = 0.0, 1.0

# ---------------------------------------------------------------- rail table columns
RAIL_CX, RAIL_CY, RAIL_R = 0, 1, 2
APEX_X, APEX_Y, TANGENT_X, TANGENT_Y, NORMAL_X, NORMAL_Y = 3, 4, 5, 6, 7, 8
WINDOW, VERTEX_XI, VERTEX_ETA = 9, 10, 11
RAIL_WIDTH = 12

# ---------------------------------------------------------------- mode codes
COARSE_NONE, LS_CIRCLE, RANSAC_CIRCLE = 0, 1, 2
RANSAC_CIRCLE_LS_PARABOLA, RANSAC_CIRCLE_RANSAC_PARABOLA, LS_CIRCLE_LS_PARABOLA = 3, 4, 5
#: coarse modes (the method's Table 2) by ``RegistrationConfig.coarse`` name
COARSE_MODES = {"none": COARSE_NONE, "ls-circle": LS_CIRCLE, "ransac-circle": RANSAC_CIRCLE,
                "ransac-circle+ls-parabola": RANSAC_CIRCLE_LS_PARABOLA,
                "ransac-circle+ransac-parabola": RANSAC_CIRCLE_RANSAC_PARABOLA, "ls": LS_CIRCLE_LS_PARABOLA}
#: fine modes
FINE_P2P, FINE_P2L = 0, 1


def segment_table(segments, vertex_normals: np.ndarray) -> np.ndarray:
    """The segments (``analytics.profile.Segment``, in contour order) as the kernels' table
    (S, TABLE_WIDTH); ``vertex_normals`` (S, 2) are the pseudo-normals of the segment starts."""
    n = len(segments)
    table = np.zeros((n, TABLE_WIDTH))
    for i, sg in enumerate(segments):
        row = table[i]
        row[S0], row[LENGTH] = sg.s0_mm, sg.length_mm
        if sg.kind == "line":
            row[KIND] = KIND_LINE
            d = (np.asarray(sg.end) - np.asarray(sg.start)) / sg.length_mm
            row[[AX, AY, DX, DY]] = (*sg.start, *d)
        else:
            row[KIND] = KIND_ARC
            row[[CX, CY, RADIUS, THETA0, SIGN, SPAN]] = (*sg.centre, sg.radius_mm, sg.theta0_rad,
                                                        np.sign(sg.sweep_rad), abs(sg.sweep_rad))
            mid = sg.theta0_rad + 0.5 * sg.sweep_rad
            row[[MID_X, MID_Y, COS_HALF_SPAN]] = (np.cos(mid), np.sin(mid), np.cos(0.5 * abs(sg.sweep_rad)))
        row[[START_X, START_Y, END_X, END_Y]] = (*sg.start, *sg.end)
        row[[START_NX, START_NY]] = vertex_normals[i]
        row[[END_NX, END_NY]] = vertex_normals[(i + 1) % n]
    return table


def rail_row(centre, radius_mm: float, apex, tangent, normal, window_mm: float, design_vertex) -> list[float]:
    """One row of the rail table (see the module docstring)."""
    row = [0.0] * RAIL_WIDTH
    row[RAIL_CX], row[RAIL_CY], row[RAIL_R] = centre[0], centre[1], radius_mm
    row[APEX_X], row[APEX_Y] = apex
    row[TANGENT_X], row[TANGENT_Y] = tangent
    row[NORMAL_X], row[NORMAL_Y] = normal
    row[WINDOW] = window_mm
    row[VERTEX_XI], row[VERTEX_ETA] = design_vertex
    return [float(v) for v in row]
