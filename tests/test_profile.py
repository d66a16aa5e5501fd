"""Design profiles: validation and vectorised geometry, concave and convex, with extra segments."""
import copy
import json

import numpy as np
import pytest

from analytics.errors import ProfileError
from analytics.profile import BoreProfile
from sensors.profiles import rail_insulator_profile
from sensors.runformat import load_profile

from .conftest import SHARED_PROFILE

PROFILES = {
    "concave": rail_insulator_profile("c", 50, 60, 40),
    "convex": rail_insulator_profile("v", 44, 80, 36, convex=True),
    "concave-fillet": rail_insulator_profile("cf", 50, 60, 40, fillet_mm=2.0),
    "convex-fillet-wide": rail_insulator_profile("vf", 70, 300, 30, convex=True, fillet_mm=1.0),
}


def test_shipped_profile_is_the_contracts_example(profile):
    shared = json.loads(SHARED_PROFILE.read_text()) if SHARED_PROFILE.exists() else None
    if shared is not None:
        assert profile.to_dict() == shared
    # perimeter: two R60 arcs of 2*asin(25/60) plus two insulators of 2*34.5436 mm
    expected = 2 * 60 * 2 * np.arcsin(25 / 60) + 2 * 2 * 34.543560573178574
    assert profile.perimeter_mm == pytest.approx(expected, abs=1e-9)
    assert profile.regions == ("upper_rail", "left_insulator", "lower_rail", "right_insulator")
    assert profile.rails["upper_rail"].concave and profile.rails["lower_rail"].concave
    assert profile.rails["upper_rail"].apex == pytest.approx((0, 40))


@pytest.mark.parametrize("name", list(PROFILES))
def test_closest_recovers_offset_points(name):
    prof = BoreProfile.from_dict(PROFILES[name])
    rng = np.random.default_rng(1)
    s = rng.uniform(0, prof.perimeter_mm, 20000)
    # stay away from junctions, where the closest point may legitimately be on the neighbour
    s = s[prof.distance_to_junction_mm(s) > 1.0]
    d = rng.uniform(-0.5, 0.5, s.size)
    q, n = prof.point_at(s)
    c = prof.closest(q + d[:, None] * n)
    assert np.abs(c.distance_mm - d).max() < 1e-9
    ds = np.abs(np.mod(c.s_mm - s + prof.perimeter_mm / 2, prof.perimeter_mm) - prof.perimeter_mm / 2)
    assert ds.max() < 1e-9
    assert np.abs(c.point - q).max() < 1e-9
    assert np.abs(c.normal - n).max() < 1e-9
    seg = prof.segment_at(s)
    assert (prof.region_of_segment(c.segment) == prof.region_of_segment(seg)).all()


@pytest.mark.parametrize("name", list(PROFILES))
def test_compiled_closest_matches_reference(name):
    prof = BoreProfile.from_dict(PROFILES[name])
    pts = np.random.default_rng(2).uniform(-90, 90, (50000, 2))
    a, b = prof.closest(pts), prof.closest_reference(pts)
    for f in ("point", "s_mm", "distance_mm", "normal"):
        assert np.allclose(getattr(a, f), getattr(b, f), atol=1e-9), f
    assert (a.segment == b.segment).all()


@pytest.mark.parametrize("name", list(PROFILES))
def test_sign_is_positive_outside_everywhere(name):
    """Inside/outside by a dense polygon test agrees with the deviation's sign, corners included."""
    prof = BoreProfile.from_dict(PROFILES[name])
    poly, _ = prof.sample(0.01)
    rng = np.random.default_rng(3)
    s = rng.uniform(0, prof.perimeter_mm, 3000)
    q, n = prof.point_at(s)
    pts = q + rng.normal(0, 1.5, (s.size, 2))
    # crossing-number test against the dense polygon
    x, y = pts[:, 0:1], pts[:, 1:2]
    x0, y0 = poly[:, 0], poly[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cross = ((y0 > y) != (y1 > y)) & (x < (x1 - x0) * (y - y0) / (y1 - y0 + 1e-300) + x0)
    inside = cross.sum(axis=1) % 2 == 1
    d = prof.closest(pts).distance_mm
    clear = np.abs(d) > 0.02  # the polygon is only good to ~1e-5 mm
    assert ((d[clear] < 0) == inside[clear]).all()


def test_convex_rail_normal_points_out_of_the_bore():
    prof = BoreProfile.from_dict(PROFILES["convex"])
    rail = prof.rails["upper_rail"]
    assert not rail.concave
    assert rail.normal == pytest.approx((0, 1))
    assert prof.closest(np.array([[0.0, 36.5]])).distance_mm[0] == pytest.approx(0.5)
    assert prof.closest(np.array([[0.0, 35.0]])).distance_mm[0] == pytest.approx(-1.0)


def _bad(mutate):
    doc = copy.deepcopy(PROFILES["concave"])
    mutate(doc)
    return doc


@pytest.mark.parametrize("mutate, field, words", [
    (lambda d: d.update(format="bore-profile/2"), "format", "bore-profile/1"),
    (lambda d: d["segments"][1].update(end=[-25, -30]), "segments[2].start", "does not start"),
    (lambda d: d["segments"][3].update(end=[25, 30]), "segments", "not closed"),
    (lambda d: d["segments"][0].update(region="rail"), "segments", "upper_rail"),
    (lambda d: d["segments"][2].update(region="upper_rail"), "segments", "exactly one"),
    (lambda d: d["segments"][0].update(radius=-60), "segments[0].radius", "positive"),
    (lambda d: d["segments"][1].update(type="spline"), "segments[1].type", "arc"),
    (lambda d: d["segments"][1].pop("start"), "segments[1].start", "point"),
    (lambda d: d.update(segments=[]), "segments", "at least 2"),
])
def test_invalid_profiles_are_refused_naming_the_field(mutate, field, words):
    with pytest.raises(ProfileError) as info:
        BoreProfile.from_dict(_bad(mutate))
    assert info.value.field == field
    assert words in str(info.value)


def test_clockwise_profile_is_refused():
    doc = copy.deepcopy(PROFILES["concave"])
    segs = []
    for s in reversed(doc["segments"]):
        if s["type"] == "line":
            segs.append(dict(s, start=s["end"], end=s["start"]))
        else:
            segs.append(dict(s, start_deg=s["end_deg"], end_deg=s["start_deg"]))
    doc["segments"] = segs
    with pytest.raises(ProfileError, match="counter-clockwise"):
        BoreProfile.from_dict(doc)


def test_profile_file_errors_name_the_file(tmp_path):
    p = tmp_path / "p.json"
    p.write_text("{not json")
    with pytest.raises(ProfileError) as info:
        load_profile(p)
    assert str(p) in str(info.value)
    with pytest.raises(ProfileError, match="not found"):
        load_profile(tmp_path / "missing.json")


def test_closest_rejects_wrong_shape(profile):
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        profile.closest(np.zeros((3, 3)))
