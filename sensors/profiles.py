"""Design profile documents (``bore-profile/1``) for the common bore shape: two rail arcs, upper and
lower, joined by two flat insulators, optionally with fillets at the four corners."""
from __future__ import annotations

import math


def rail_insulator_profile(name: str, width_mm: float = 50.0, rail_radius_mm: float = 60.0,
                           apex_height_mm: float = 40.0, convex: bool = False,
                           fillet_mm: float = 0.0) -> dict:
    """A ``bore-profile/1`` document, counter-clockwise from the upper rail.

    Rails are arcs of ``rail_radius_mm`` whose apex is at y = +/- ``apex_height_mm``; concave rails
    (the default) curve away from the bore centre, convex ones bulge into it. Insulators are the
    vertical lines x = +/- width_mm / 2. ``fillet_mm`` > 0 replaces each rail-insulator corner by a
    short line chamfer of that length (region ``fillet``), to exercise profiles with extra segments.
    """
    r, h, w = rail_radius_mm, apex_height_mm, width_mm / 2.0
    if w >= r:
        raise ValueError("width_mm / 2 must be smaller than rail_radius_mm")
    half = math.degrees(math.asin(w / r))
    sag = r - math.sqrt(r * r - w * w)
    segs = []
    if not convex:  # centre below the upper apex, inside the bore
        cu, cl = (0.0, h - r), (0.0, -h + r)
        corner_y = h - sag
        upper = {"type": "arc", "region": "upper_rail", "center": list(cu), "radius": r,
                 "start_deg": 90 - half, "end_deg": 90 + half}
        lower = {"type": "arc", "region": "lower_rail", "center": list(cl), "radius": r,
                 "start_deg": 270 - half, "end_deg": 270 + half}
    else:  # centre above the upper apex, outside the bore; traversed clockwise about it
        cu, cl = (0.0, h + r), (0.0, -h - r)
        corner_y = h + sag
        upper = {"type": "arc", "region": "upper_rail", "center": list(cu), "radius": r,
                 "start_deg": 270 + half, "end_deg": 270 - half}
        lower = {"type": "arc", "region": "lower_rail", "center": list(cl), "radius": r,
                 "start_deg": 90 + half, "end_deg": 90 - half}
    corners = {"ul": (-w, corner_y), "ll": (-w, -corner_y), "lr": (w, -corner_y), "ur": (w, corner_y)}
    if fillet_mm <= 0:
        segs = [upper, {"type": "line", "region": "left_insulator", "start": list(corners["ul"]), "end": list(corners["ll"])},
                lower, {"type": "line", "region": "right_insulator", "start": list(corners["lr"]), "end": list(corners["ur"])}]
        return {"format": "bore-profile/1", "name": name, "units": "mm", "segments": segs}

    # shorten every rail arc by an angle, insert chamfer lines between arc ends and insulators
    def arc_point(c, a_deg):
        return [c[0] + r * math.cos(math.radians(a_deg)), c[1] + r * math.sin(math.radians(a_deg))]

    d = math.degrees(fillet_mm / r)
    sgn = 1 if not convex else -1
    upper = dict(upper, start_deg=upper["start_deg"] + sgn * d, end_deg=upper["end_deg"] - sgn * d)
    lower = dict(lower, start_deg=lower["start_deg"] + sgn * d, end_deg=lower["end_deg"] - sgn * d)
    u0, u1 = arc_point(cu, upper["start_deg"]), arc_point(cu, upper["end_deg"])
    l0, l1 = arc_point(cl, lower["start_deg"]), arc_point(cl, lower["end_deg"])
    ul = [-w, corner_y - fillet_mm]
    ll = [-w, -corner_y + fillet_mm]
    lr = [w, -corner_y + fillet_mm]
    ur = [w, corner_y - fillet_mm]
    segs = [upper,
            {"type": "line", "region": "fillet", "start": u1, "end": ul},
            {"type": "line", "region": "left_insulator", "start": ul, "end": ll},
            {"type": "line", "region": "fillet", "start": ll, "end": l0},
            lower,
            {"type": "line", "region": "fillet", "start": l1, "end": lr},
            {"type": "line", "region": "right_insulator", "start": lr, "end": ur},
            {"type": "line", "region": "fillet", "start": ur, "end": u0}]
    return {"format": "bore-profile/1", "name": name, "units": "mm", "segments": segs}
