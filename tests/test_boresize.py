"""Bore height and width (analytics/boresize.py) against the simulator's truth, on worn bores."""
from dataclasses import replace

import numpy as np
import pytest

from analytics.boresize import SizeConfig, bore_size, flag_size_events, size_layout, size_summary
from analytics.deviation import deviation_grid
from analytics.events import flag_events
from analytics.registration import register_frames
from sensors.simulator import LauncherModel, default_foreign_body, simulate_run, with_scan

from pipelines.bench.targets import ACCEPTANCE

from .conftest import SCAN

SIZE_SCAN = with_scan(SCAN, n_frames=150)
SUB = 11  # samples across a bin for its true size


def truth_size_um(sim, layout) -> np.ndarray:
    """True size deviation (um) per frame and position (F, P): the true surfaces' offsets along the
    measured axis from their design, A minus B (times the measure's sign), averaged across the bin."""
    lm, prof, tr = sim.launcher, sim.launcher.profile, sim.truth
    out = np.full((tr.z_mm.size, layout.n_positions), np.nan)
    off = ((np.arange(SUB) + 0.5) / SUB - 0.5) * layout.bin_mm
    for m, ((a, b), axis) in enumerate(zip(layout.surfaces, layout.axis)):
        cols = np.flatnonzero(layout.measure == m)
        p = layout.position_mm[cols][:, None] + off[None, :]
        offs = []
        for surf in (a, b):
            s = np.concatenate([np.arange(prof.segments[i].s0_mm, prof.segments[i].s1_mm, 0.005)
                                for i in surf.segments])
            q, n = prof.point_at(s)
            dev = lm.deviation_mm(s[None, :], tr.z_mm[:, None], sim.shots, tr.extra_pits, tr.foreign_body)
            pts = q[None] + dev[..., None] * n[None]
            d = np.empty((tr.z_mm.size,) + p.shape)
            for f in range(tr.z_mm.size):
                pp, cc = pts[f, :, axis], pts[f, :, 1 - axis]
                o = np.argsort(pp)
                d[f] = np.interp(p, pp[o], cc[o]) - surf.c_at(p)
            offs.append(d)
        out[:, cols] = 1000.0 * layout.sign[m] * (offs[0] - offs[1]).mean(axis=-1)
    return out


def _errors(sim, size, margin_mm=2.0):
    truth = truth_size_um(sim, size.layout)
    dense = size.dense(where=size.trusted)
    use = np.isfinite(dense)
    fb = sim.truth.foreign_body
    if fb is not None:  # off the body's edges (as the deviation grid's test)
        for s_col in (size.layout.s_mm, size.layout.s_opposite_mm):
            s = s_col[None, :]
            z = sim.truth.z_mm[:, None]
            use &= ~(fb.covers(s, z, margin_mm, 2 * SCAN.step_mm) & ~fb.covers(s, z, -margin_mm, -2 * SCAN.step_mm))
    return (dense - truth)[use], use, truth


def _measure(sim, profile, config=SizeConfig()):
    frames = sim.padded()
    reg = register_frames(frames, profile)
    return reg, bore_size(frames, reg, profile, config)


@pytest.fixture(scope="module")
def launcher_unequal(profile):
    # the armature leaning to one side: the upper rail wears 6x faster than the lower one
    return LauncherModel.build("L-UNEQ", profile, seed=5, bore_length_mm=2000.0,
                               rail_wear_um_per_shot=(0.30, 0.05))


@pytest.mark.parametrize("shots", [0, 3000])
def test_size_error_on_worn_bores(launcher, profile, shots):
    sim = simulate_run(launcher, shots, np.random.default_rng(4000 + shots), SIZE_SCAN)
    _, size = _measure(sim, profile)
    err, use, truth = _errors(sim, size)
    assert set(size.layout.measures) == {"height", "width"}
    assert use.mean() > 0.9, "most (frame, position) cells are measured"
    for m in range(2):
        e = err[np.broadcast_to(size.layout.measure == m, use.shape)[use]]
        assert np.percentile(np.abs(e), 99) <= ACCEPTANCE.size_p99_um, (size.layout.measures[m], shots)
    if shots:  # the bore really is worn: the test is not against a flat truth
        assert np.nanmax(truth[:, size.layout.measure == 0]) > 300


def test_size_error_with_unequal_rails(launcher_unequal, profile):
    sim = simulate_run(launcher_unequal, 3000, np.random.default_rng(77), SIZE_SCAN)
    _, size = _measure(sim, profile)
    err, use, truth = _errors(sim, size)
    assert np.percentile(np.abs(err), 99) <= ACCEPTANCE.size_p99_um
    assert np.nanmax(truth[:, size.layout.measure == 0]) > 600


def test_a_foreign_body_does_not_shift_the_size_median(launcher, profile):
    sim = simulate_run(launcher, 300, np.random.default_rng(301), SIZE_SCAN,
                       foreign_body=default_foreign_body(launcher, SIZE_SCAN))
    clean = simulate_run(launcher, 300, np.random.default_rng(301), SIZE_SCAN)
    frames = sim.padded()
    reg = register_frames(frames, profile)
    grid = flag_events(deviation_grid(frames, reg, profile))
    size = flag_size_events(bore_size(frames, reg, profile), profile, grid)
    err, _, truth = _errors(sim, size)
    assert np.percentile(np.abs(err), 99) <= ACCEPTANCE.size_p99_um
    # the body closes the bore's width by its 5 mm where it is, and those cells are events
    width = size.layout.measure[size.position] == 1
    body = width & (size.size_dev_um < -4000)
    assert body.sum() > 20
    assert np.all(np.abs(size.size_dev_um[body] + 5000) < ACCEPTANCE.foreign_body_tol_um + 25)
    assert size.event[body].mean() > 0.9
    # ... and the run's summary is the clean run's: the body is an event, not wear
    with_body = size_summary(size)
    _, size_clean = _measure(clean, profile)
    without = size_summary(size_clean)
    i = with_body.measure.index("width")
    assert abs(with_body.p50_dev_um[i] - without.p50_dev_um[i]) < 3.0
    assert with_body.min_dev_um[i] > -200, "the body is not the width's minimum"


def test_size_does_not_depend_on_the_vertical_offset(launcher, profile):
    """The height is the same when every frame's ty is off by 0.3 mm (and the width when tx is)."""
    sim = simulate_run(launcher, 1500, np.random.default_rng(9), with_scan(SCAN, n_frames=40))
    frames = sim.padded()
    reg = register_frames(frames, profile)
    size = bore_size(frames, reg, profile)
    for axis, m in ((1, 0), (0, 1)):
        name = ("tx_mm", "ty_mm")[axis]
        moved = bore_size(frames, replace(reg, **{name: getattr(reg, name) + 0.3}), profile)
        a, b = size.dense(), moved.dense()
        cols = size.layout.measure == m
        both = np.isfinite(a[:, cols]) & np.isfinite(b[:, cols])
        assert both.mean() > 0.8  # all but the occluded sector
        assert np.percentile(np.abs((a[:, cols] - b[:, cols])[both]), 99) < 1.0


def test_engines_agree(sim600, profile):
    frames = sim600.padded().subset(np.arange(30))
    reg = register_frames(frames, profile)
    a = bore_size(frames, reg, profile, SizeConfig(engine="numba"))
    b = bore_size(frames, reg, profile, SizeConfig(engine="numpy"))
    assert np.array_equal(a.position, b.position) and np.array_equal(a.frame_pos, b.frame_pos)
    assert np.allclose(a.size_dev_um, b.size_dev_um, atol=1e-6)
    # the point noise (10 um) over ~8 points a side: a few um per cell
    assert 2.0 < np.median(a.noise_um) < 10.0


def test_layout_of_the_standard_and_convex_profiles(profile, convex_profile):
    lay = size_layout(profile)
    h = lay.measure == lay.measures.index("height")
    w = lay.measure == lay.measures.index("width")
    # concave R60, rails 40 mm from the centre at x = 0, insulators 50 mm apart
    assert lay.design_mm[h][np.argmin(np.abs(lay.position_mm[h]))] == pytest.approx(80.0, abs=0.02)
    assert np.allclose(lay.design_mm[w], 50.0)
    assert np.all(np.diff(lay.position_mm[h]) == pytest.approx(1.0))
    conv = size_layout(convex_profile)
    assert set(conv.measures) == {"height", "width"} and np.all(conv.design_mm > 0)
