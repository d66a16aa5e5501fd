"""Deviation grid, straightness and region summaries against the simulator's truth."""
import numpy as np
import pytest

from analytics.attitude import attitude_deviation_um
from analytics.deviation import DeviationConfig, deviation_grid, group_median, region_summary
from analytics.errors import DegenerateFitError
from analytics.registration import register_frames
from analytics.straightness import axial_z_mm, eq8_um, straightness

from pipelines.bench.targets import ACCEPTANCE

from .conftest import SCAN


@pytest.fixture(scope="module")
def fb_result(sim_fb, profile):
    frames = sim_fb.padded()
    reg = register_frames(frames, profile)
    return reg, deviation_grid(frames, reg, profile)


@pytest.fixture(scope="module")
def worn_result(sim600, profile):
    frames = sim600.padded()
    reg = register_frames(frames, profile)
    return reg, deviation_grid(frames, reg, profile)


def _grid_error(sim, grid):
    """Errors of every cell with enough support (trusted), junction bins included (issue 12)."""
    dense = grid.dense(where=grid.trusted)
    truth = sim.truth_grid_um(grid.bins.centres_mm, grid.bins.width_mm)
    use = np.isfinite(dense)
    fb = sim.truth.foreign_body
    if fb is not None:
        near_edge = fb.covers(grid.bins.centres_mm[None, :], sim.truth.z_mm[:, None], 2.0, 2 * SCAN.step_mm) & \
            ~fb.covers(grid.bins.centres_mm[None, :], sim.truth.z_mm[:, None], -2.0, -2 * SCAN.step_mm)
        use &= ~near_edge
    return (dense - truth)[use], use


def test_grid_error_on_a_worn_bore(sim600, worn_result):
    err, use = _grid_error(sim600, worn_result[1])
    assert use.sum() > 0.8 * use.size * 0.9
    junction = worn_result[1].bins.at_junction
    assert np.percentile(np.abs((worn_result[1].dense(where=worn_result[1].trusted)
                                 - sim600.truth_grid_um(worn_result[1].bins.centres_mm, worn_result[1].bins.width_mm))
                                [:, junction][use[:, junction]]), 99) <= ACCEPTANCE.grid_p99_um
    assert np.percentile(np.abs(err), 99) <= ACCEPTANCE.grid_p99_um
    # the bore really is worn: the check is not against a flat truth
    assert sim600.truth_grid_um(worn_result[1].bins.centres_mm).max() > 80


def test_grid_error_with_foreign_body(sim_fb, fb_result):
    err, _ = _grid_error(sim_fb, fb_result[1])
    assert np.percentile(np.abs(err), 99) <= ACCEPTANCE.grid_p99_um


def test_foreign_body_reads_minus_5000_um(sim_fb, fb_result):
    grid = fb_result[1]
    fb = sim_fb.truth.foreign_body
    dense = grid.dense()
    inside = fb.covers(grid.bins.centres_mm[None, :], sim_fb.truth.z_mm[:, None], -1.0, -1.0)
    vals = dense[inside & np.isfinite(dense)]
    assert vals.size >= 20
    assert np.abs(vals + 1000 * fb.height_mm).max() <= ACCEPTANCE.foreign_body_tol_um


def test_straightness_recovers_centre_line(sim_fb, fb_result):
    reg = fb_result[0]
    fr, meta = sim_fb.frames, sim_fb.meta
    z = axial_z_mm(fr["range_mm"], meta["range_offset_mm"], meta["trolley"]["reflector_to_laser_plane_mm"])
    assert np.abs(z - sim_fb.truth.z_mm).max() < 0.2
    st = straightness(z, np.stack([fr["spot_x_mm"], fr["spot_y_mm"]], 1), reg.roll_rad, reg.t_mm)
    t = sim_fb.truth
    assert np.abs(t.side_um).max() > 50 and np.abs(t.arch_um).max() > 50  # a real bow to recover
    assert np.sqrt(np.mean((st.side_um - t.side_um) ** 2)) <= ACCEPTANCE.straightness_rms_um
    assert np.sqrt(np.mean((st.arch_um - t.arch_um) ** 2)) <= ACCEPTANCE.straightness_rms_um


def test_eq8_is_zero_on_a_straight_tilted_line_and_signed():
    z = np.linspace(100, 5000, 50)
    assert np.abs(eq8_um(z, 0.3 + 1e-4 * z)).max() < 1e-9
    # the centre bows towards +x: the spot (beam relative to the centre) moves towards -x
    bow = 0.2 * np.sin(np.pi * (z - z[0]) / (z[-1] - z[0]))
    side = eq8_um(z, -bow)
    assert side[25] == pytest.approx(1000 * bow[25])
    spot = -bow.copy()
    spot[[0, 7]] = np.nan  # the chord starts at the first valid frame
    side2 = eq8_um(z, spot)
    assert np.isnan(side2[7]) and side2[1] == pytest.approx(0.0)
    with pytest.raises(DegenerateFitError):
        eq8_um(z[:3], np.array([np.nan, 1.0, np.nan]))


def test_group_median_matches_numpy():
    rng = np.random.default_rng(0)
    key = rng.integers(0, 50, 5000)
    val = rng.normal(size=5000)
    k, med, cnt = group_median(key, val)
    for i in range(0, 50, 7):
        assert med[k == i][0] == pytest.approx(np.median(val[key == i]))
        assert cnt[k == i][0] == (key == i).sum()


def test_region_summary_matches_numpy(worn_result):
    grid = worn_result[1]
    summ = region_summary(grid)
    assert set(summ.region) == set(grid.bins.regions)
    i = summ.region.index("upper_rail")
    v = grid.deviation_um[grid.region == grid.bins.regions.index("upper_rail")]
    assert summ.p99_um[i] == pytest.approx(np.percentile(v, 99))
    assert summ.min_um[i] == v.min() and summ.n_cells[i] == v.size
    # worn rails: positive; deposits on insulators: their 1st percentile is negative
    assert summ.mean_um[i] > 10
    assert summ.p01_um[summ.region.index("left_insulator")] < -10


def test_bin_width_is_configurable(sim600, profile, worn_result):
    frames = sim600.padded().subset(np.arange(20))
    reg = register_frames(frames, profile)
    g2 = deviation_grid(frames, reg, profile, DeviationConfig(bin_mm=2.0))
    bins = g2.bins
    lengths = np.array([s.length_mm for s in profile.segments])
    assert bins.n_bins == int(np.round(lengths / 2.0).sum())  # per segment: shorter or merged end bins
    assert 1.0 <= bins.width_mm.min() and bins.width_mm.max() < 3.0
    assert bins.centres_mm[-1] < profile.perimeter_mm and bins.hi_mm[-1] == pytest.approx(profile.perimeter_mm)


def test_attitude_reproduces_table_1():
    """Eq. 14-15, the method's Table 1 calculation row: L = 150 mm, y_r = 40 mm."""
    dev = attitude_deviation_um([0, 3, 5], wheelbase_mm=150, y_r_mm=40)
    assert np.round(dev, 1).tolist() == [0.0, 8.0, 22.2]


def test_eq8a_ends_from_a_line_of_frames():
    """Eq. 8a: with ``end_frames = k`` the chord's ends come from the least-squares line of the first
    (last) k valid frames; exact on a straight tilted line, within 0.05 um of eq. 8 on a bow (its
    curvature over 11 frames), eq. 8 itself for k = 1, and k clipped to half the valid frames."""
    z = np.linspace(100, 5000, 200)
    assert np.abs(eq8_um(z, 0.3 + 1e-4 * z, 11)).max() < 1e-9
    bow = 0.2 * np.sin(np.pi * (z - z[0]) / (z[-1] - z[0]))
    assert np.abs(eq8_um(z, -bow, 11) - eq8_um(z, -bow)).max() < 0.05
    noisy = -bow + np.r_[5e-3, np.zeros(198), -5e-3]  # two bad end spots: eq. 8 carries them whole
    assert np.abs(eq8_um(z, noisy, 11) - eq8_um(z, -bow, 11))[50] < 0.6 * np.abs(eq8_um(z, noisy) - eq8_um(z, -bow))[50]
    assert np.isfinite(eq8_um(z[:3], np.array([1.0, 2.0, 3.5]), 11)).all()
