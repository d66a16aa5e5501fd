"""Where it wears: common z grid, wear-rate map, change detection between inspections, repeatability."""
import numpy as np
import pytest

from analytics.zgrid import ZGrid, rate_map, resample_z
from tests.helpers import ingest, ingest_ok
from sensors.simulator import Pit, ScanConfig, save_run, simulate_run
from storage.store import Store

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


# a pit of 0.3 mm x 5 mm x 10 mm (depth x contour width x axial length): a Gaussian pit whose
# +-2 sigma extent is 5 mm in s and 10 mm in z
PIT = dict(depth_mm=0.3, sigma_s_mm=1.25, sigma_z_mm=2.5, mature_shots=1)
Z_TOL_MM, S_TOL_MM, DEPTH_TOL_UM = 6.0, 2.0, 30.0
ICC_MIN = 0.98


@pytest.fixture(scope="module")
def inspections(tmp_path_factory, launcher, profile):
    """Two repeats at 600 shots, then an inspection at 700 shots after a pit appeared at 650.
    The trolley steps 2 mm here (see the notes: at 6 mm a 10 mm long pit is seen by one or two frames)."""
    scan = ScanConfig(n_frames=150, step_mm=2.0)
    seg = profile.segments[profile.rails["upper_rail"].segment]
    pit = Pit(s_mm=seg.s0_mm + 0.37 * seg.length_mm, z_mm=scan.z_start_mm + 151.3, born_shot=650, **PIT)
    root = tmp_path_factory.mktemp("changes")
    store = Store(root / "store")
    sims = [simulate_run(launcher, 600, np.random.default_rng(61), scan, repeat=0),
            simulate_run(launcher, 600, np.random.default_rng(62), scan, repeat=1),
            simulate_run(launcher, 700, np.random.default_rng(71), scan, extra_pits=(pit,))]
    for i, sim in enumerate(sims):
        ingest_ok(save_run(sim, root / "runs" / sim.meta["run_id"]), store, refresh=i == len(sims) - 1)
    return store, pit, sims


def test_no_findings_between_repeats(inspections):
    store, _, sims = inspections
    n = store.query(f"SELECT count(*) AS n FROM findings WHERE run_id = '{sims[1].meta['run_id']}'").column(0)[0].as_py()
    assert n == 0


def test_the_new_pit_is_found(inspections):
    store, pit, sims = inspections
    rows = store.query(f"SELECT * FROM findings WHERE run_id = '{sims[2].meta['run_id']}' "
                       "ORDER BY abs(depth_um) DESC").to_pylist()
    assert rows, "no finding"
    f = rows[0]
    assert f["kind"] == "wear" and f["region"] == "upper_rail"
    assert f["previous_run_id"] == sims[1].meta["run_id"]
    assert abs(f["z_peak_mm"] - pit.z_mm) <= Z_TOL_MM
    assert abs(f["s_peak_mm"] - pit.s_mm) <= S_TOL_MM
    assert abs(f["depth_um"] - 1000 * pit.depth_mm) <= DEPTH_TOL_UM
    assert f["z_min_mm"] <= pit.z_mm <= f["z_max_mm"] and f["s_min_mm"] <= pit.s_mm <= f["s_max_mm"]
    # volume of the Gaussian pit above the 50 um threshold is a part of 2 pi sx sz d = 5.9 mm^3
    assert 1.0 < f["volume_mm3"] < 6.5 and f["area_mm2"] > 5
    assert len(rows) <= 2  # nothing else changed locally


@pytest.fixture(scope="module")
def repeats(tmp_path_factory, launcher):
    """Three repeated inspections at 900 shots over 1.8 m of the 2 m launcher (its whole bow)."""
    scan = ScanConfig(n_frames=300, points_per_frame=1000)
    root = tmp_path_factory.mktemp("repeats")
    store = Store(root / "store")
    for r in range(3):
        sim = simulate_run(launcher, 900, np.random.default_rng([90, r]), scan, repeat=r)
        ingest_ok(save_run(sim, root / sim.meta["run_id"]), store, refresh=False)
    return store


def test_three_repeats_give_no_findings(repeats):
    """Issue 12: repeated inspections at one shot count, nothing changed: no finding between them."""
    from pipelines.fleet import refresh_launcher

    counts = refresh_launcher(repeats, "L01")
    assert counts["findings"] == 0 and counts["events"] == 0
    assert repeats.query("SELECT count(*) FROM findings").column(0)[0].as_py() == 0


def test_the_pit_finding_carries_its_support(inspections):
    store, pit, sims = inspections
    f = store.query(f"SELECT * FROM findings WHERE run_id = '{sims[2].meta['run_id']}' "
                    "ORDER BY abs(depth_um) DESC").to_pylist()[0]
    assert f["n_frames"] >= 3 and f["n_measured"] >= 6      # 10 mm long at a 2 mm step: several frames
    assert f["snr"] > 10 and 1.0 < f["noise_um"] < 20.0


def test_repeatability_icc_of_straightness(repeats):
    from pipelines.fleet import repeatability

    res = {r["quantity"]: r for r in repeatability(repeats, "L01")}
    assert res["side_um"]["icc"] >= ICC_MIN and res["arch_um"]["icc"] >= ICC_MIN
    for q in ("side_um", "arch_um", "deviation_um"):
        assert res[q]["ci_low"] <= res[q]["icc"] <= res[q]["ci_high"] and res[q]["n_runs"] == 3


def test_resample_and_rate_map_recover_a_known_rate():
    rng = np.random.default_rng(0)
    s = np.arange(10) + 0.5
    shots = np.array([0, 500, 1000, 1500])
    rate = np.linspace(0.05, 0.2, 10)  # um/shot per contour bin
    grids = []
    for sh in shots:
        z = 100 + 6.0 * np.arange(50) + rng.uniform(-0.2, 0.2, 50)
        dense = rate[None, :] * sh + 0.01 * z[:, None] + rng.normal(0, 1, (50, 10))
        grids.append(resample_z(z, dense, 6.0, 1.0, s))
    assert isinstance(grids[0], ZGrid) and grids[0].z_mm[0] >= 100
    rm = rate_map(grids, shots)
    got = np.nanmedian(rm.rate_um_per_shot, axis=0)
    assert np.allclose(got, rate, atol=0.003)
    worst = np.unravel_index(np.nanargmax(rm.rate_um_per_shot), rm.rate_um_per_shot.shape)
    assert worst[1] >= 8
