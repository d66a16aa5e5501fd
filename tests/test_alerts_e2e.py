"""Straightness and rate-of-change alerts end to end: simulated launchers, ingested, refreshed,
alerts at the level the simulator's truth puts them at."""
import numpy as np
import pytest

from analytics.limits import MaintenanceLimits
from tests.helpers import ingest, ingest_ok
from sensors.simulator import LauncherModel, ScanConfig, save_run, simulate_run
from storage.store import Store

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


SCAN = ScanConfig(n_frames=80, points_per_frame=800)
BORE_MM = SCAN.z_start_mm + SCAN.step_mm * SCAN.n_frames + 10


def _level(value, watch, warning, limit):
    return None if value < watch else "watch" if value < warning else "warning" if value < limit else "limit"


def test_straightness_alert_follows_the_growing_bow(tmp_path, profile):
    # a side bow of 0.3 mm growing by 150 % per 1000 shots: max |side_um| ~ 300 -> 1200 um over the campaign
    model = LauncherModel.build("S01", profile, seed=4, bore_length_mm=BORE_MM, n_pits=0, bow_side_mm=0.3,
                                bow_arch_mm=0.05, bow_growth_per_kshot=1.5)
    shots = [0, 400, 800, 1200, 1600]
    sims = [simulate_run(model, sh, np.random.default_rng([8, sh]), SCAN) for sh in shots]
    truth = [float(np.abs(s.truth.side_um).max()) for s in sims]
    # levels placed between the true values (>= 40 um from each), so the expected level is unambiguous
    t = sorted(truth)
    watch, warning, limit = (t[0] + t[1]) / 2, (t[2] + t[3]) / 2, (t[3] + t[4]) / 2
    assert min(abs(v - lv) for v in truth for lv in (watch, warning, limit)) > 40
    limits = MaintenanceLimits.from_toml(f"""
[straightness]
max_abs_side_um = {{ watch = {watch}, warning = {warning}, limit = {limit} }}
[rate]
metrics = []
""", "test-limits")
    store = Store(tmp_path / "store")
    seen = []
    for sh, sim in zip(shots, sims):
        ingest_ok(save_run(sim, tmp_path / "runs" / str(sh)), store, limits=limits)
        rows = store.query("SELECT level FROM alerts WHERE metric = 'max_abs_side_um' AND status = 'open'").to_pylist()
        seen.append(rows[0]["level"] if rows else None)
    assert seen == [_level(v, watch, warning, limit) for v in truth]
    assert seen[-1] == "limit"
    (a,) = store.query("SELECT * FROM alerts WHERE metric = 'max_abs_side_um'").to_pylist()
    assert a["region"] == "bore" and a["threshold"] == limit and abs(a["value"] - truth[-1]) < 15


def test_rate_alert_for_a_launcher_wearing_far_faster_than_the_fleet(tmp_path, profile):
    """Two launchers of a fleet; the second wears its rails 4x faster: a rate-vs-fleet alert at the
    'warning' level (3x <= ratio < 5x) for it, none for the first. (Rate limits apply to the
    region/metric pairs that have level limits; these are set out of reach.)"""
    limits = MaintenanceLimits.from_toml("""
[regions.upper_rail]
p99_um = { watch = 5000.0, warning = 6000.0, limit = 7000.0 }
[regions.lower_rail]
p99_um = { watch = 5000.0, warning = 6000.0, limit = 7000.0 }
[rate]
metrics = ["p99_um"]
min_shots = 50
min_rate_um_per_shot = 0.02
own = { watch = 20.0, warning = 30.0, limit = 50.0 }
fleet = { watch = 2.0, warning = 3.0, limit = 5.0 }
""", "test-limits")
    store = Store(tmp_path / "store")
    for lid, rate in (("F01", (0.15, 0.15)), ("F02", (0.6, 0.6))):
        model = LauncherModel.build(lid, profile, seed=5, bore_length_mm=BORE_MM, n_pits=0,
                                    rail_wear_um_per_shot=rate, ablation_bands=())
        for sh in (0, 500, 1000):
            sim = simulate_run(model, sh, np.random.default_rng([9, sh, len(lid)]), SCAN)
            ingest_ok(save_run(sim, tmp_path / lid / str(sh)), store, limits=limits, refresh=False)
    from pipelines.fleet import refresh_launcher

    for lid in ("F01", "F02"):
        refresh_launcher(store, lid, limits)
    rows = store.query("SELECT launcher_id, region, metric, level, value, threshold FROM alerts "
                       "WHERE metric LIKE '%rate_vs_fleet' AND status = 'open' ORDER BY launcher_id, region").to_pylist()
    assert {r["launcher_id"] for r in rows} == {"F02"}
    assert {r["region"] for r in rows} == {"upper_rail", "lower_rail"}
    for r in rows:
        assert r["level"] == "warning"        # 4x the fleet's rate
        assert 0.5 < r["value"] < 0.75        # the measured rate, um/shot (truth at the rail's p99 ~0.6)
