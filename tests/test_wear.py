"""Wear trends, forecasts, alerts and maintenance on a simulated 9-inspection campaign with known wear.

One campaign is ingested run by run (each ingest refreshes the launcher's fleet datasets, as
``bore ingest`` does), then a run after a simulated maintenance.
"""
import numpy as np
import pytest

from analytics.deviation import ContourBins
from analytics.limits import MaintenanceLimits
from analytics.profile import RAIL_REGIONS
from analytics.wear import fit_trend
from tests.helpers import ingest, ingest_ok
from sensors.simulator import LauncherModel, ScanConfig, save_run, simulate_run
from storage.store import Store

SHOTS = list(range(0, 2001, 250))       # 9 inspections
MAINTENANCE_SHOT, AFTER_SHOT = 2100, 2250
RATE_TOL = 0.05                         # the issue: p99 rate within 5 % of the truth
FORECAST_TOL = 0.10                     # forecast of the 500 um limit within 10 %
LIMIT_UM = 500.0
# upper-rail p99 levels placed >= 15 um from every inspection's true p99 (0, 42, 84, ... 335 um)
LIMITS_TOML = """
[regions.upper_rail]
p99_um = { watch = 105.0, warning = 230.0, limit = 315.0 }
[regions.lower_rail]
p99_um = { watch = 400.0, warning = 450.0, limit = 500.0 }
[rate]
metrics = []
"""


@pytest.fixture(scope="module")
def campaign(tmp_path_factory, profile):
    model = LauncherModel.build("W01", profile, seed=11, bore_length_mm=2000.0, n_pits=0,
                                maintenance_shots=(MAINTENANCE_SHOT,))
    scan = ScanConfig(n_frames=120)
    bins = ContourBins.for_profile(profile, 1.0)
    root = tmp_path_factory.mktemp("campaign")
    store = Store(root / "store")
    limits = MaintenanceLimits.from_toml(LIMITS_TOML, "test-limits")
    truth_p99, levels_after = [], []
    for sh in SHOTS + [AFTER_SHOT]:
        sim = simulate_run(model, sh, np.random.default_rng([5, sh]), scan)
        g = sim.truth_grid_um(bins.centres_mm, bins.width_mm)
        truth_p99.append([np.percentile(g[:, bins.region == profile.regions.index(r)], 99) for r in RAIL_REGIONS])
        ingest_ok(save_run(sim, root / "runs" / f"{sh}"), store, limits=limits)
        rows = store.query("SELECT level, status FROM alerts WHERE region = 'upper_rail' AND metric = 'p99_um' "
                           "AND status = 'open'").to_pylist()
        levels_after.append(rows[0]["level"] if rows else None)
        if sh == SHOTS[-1]:
            trends = {(r["region"], r["metric"]): r for r in store.query("SELECT * FROM wear_trends").to_pylist()}
    return {"store": store, "truth_p99": np.array(truth_p99), "levels": levels_after, "trends": trends,
            "limits": limits}


def truth_line(campaign, rail):
    y = campaign["truth_p99"][:len(SHOTS), RAIL_REGIONS.index(rail)]
    return np.polyfit(SHOTS, y, 1)


@pytest.mark.e2e  # a store end to end
def test_p99_rate_of_the_rails_matches_the_truth(campaign):
    rates, truths = [], []
    for rail in RAIL_REGIONS:
        t = campaign["trends"][(rail, "p99_um")]
        truth_rate = truth_line(campaign, rail)[0]
        rates.append(t["rate_um_per_shot"])
        truths.append(truth_rate)
        assert t["n_runs"] == 9 and t["significant"]
        assert t["rate_low_um_per_shot"] <= t["rate_um_per_shot"] <= t["rate_high_um_per_shot"]
    # each rail within 5 %. Registration cannot see the bore's vertical offset directly when both rails
    # wear (the flat insulators fix x only); the default point-to-line fine stage, stopped by the
    # method's rule, reads both rails within about 2 % here (TrICP with the step rule: +1.5 % / -5.4 %).
    for r, t in zip(rates, truths):
        assert abs(r / t - 1) < RATE_TOL
    assert abs(np.mean(rates) / np.mean(truths) - 1) < RATE_TOL


@pytest.mark.e2e  # a store end to end
@pytest.mark.parametrize("rail", RAIL_REGIONS)
def test_forecast_of_500um_within_10pct_and_covered_by_the_90pct_interval(campaign, rail):
    slope, icpt = truth_line(campaign, rail)
    truth = (LIMIT_UM - icpt) / slope
    rows = campaign["store"].query(f"SELECT shot_count, p99_um FROM region_summary WHERE region = '{rail}' "
                                   f"AND shot_count <= {SHOTS[-1]}").to_pydict()
    fc = fit_trend(rows["shot_count"], rows["p99_um"]).forecast(LIMIT_UM)
    assert fc.status == "ok"
    assert abs(fc.shots / truth - 1) < FORECAST_TOL
    assert fc.shots_low <= truth <= fc.shots_high
    if rail == "lower_rail":  # its limit in the limits file is 500 um: the stored forecast is the same
        t = campaign["trends"][(rail, "p99_um")]
        assert t["threshold_um"] == LIMIT_UM and t["confidence"] == 0.90
        assert t["forecast_shot_count"] == pytest.approx(fc.shots)
        # the stored interval is the fit's, widened by the runs' stated systematic uncertainty
        # (analytics.wear: the central forecast is unchanged)
        assert t["forecast_low_shot_count"] <= fc.shots_low + 1e-6 and t["forecast_high_shot_count"] >= fc.shots_high - 1e-6
        assert t["systematic_u95_um"] is not None


def test_too_little_data_says_so():
    tr = fit_trend([0, 300], [1.0, 40.0])
    assert not tr.significant and "too little data" in tr.status
    assert np.isnan(tr.forecast(500.0).shots) and "no forecast" in tr.forecast(500.0).status
    tr1 = fit_trend([600], [50.0])
    assert np.isnan(tr1.rate_um_per_shot) and "too little data" in tr1.status


def test_flat_noisy_metric_is_not_significant():
    rng = np.random.default_rng(3)
    x = np.arange(0, 2001, 250)
    tr = fit_trend(x, 10 + rng.normal(0, 5, x.size))
    assert tr.p_value > 0.05 or abs(tr.rate_um_per_shot) < 0.01


@pytest.mark.e2e  # a store end to end
def test_alerts_escalate_at_the_right_level_and_clear_after_maintenance(campaign):
    # expected level after each inspection, from the TRUE p99 of the upper rail
    lv = campaign["limits"].levels_for("upper_rail", "p99_um")
    names = [None, "watch", "warning", "limit"]
    expected = [names[int(k)] for k in lv.level(campaign["truth_p99"][:, 0])]
    assert expected[-2] == "limit" and expected[-1] is None  # the campaign crosses every level, then maintenance
    assert set(expected) == {None, "watch", "warning", "limit"}
    assert campaign["levels"] == expected
    rows = campaign["store"].query("SELECT * FROM alerts WHERE region = 'upper_rail' AND metric = 'p99_um'").to_pylist()
    assert len(rows) == 1
    a = rows[0]
    assert a["status"] == "cleared" and a["cleared_shot_count"] == AFTER_SHOT and a["max_level"] == "limit"
    assert a["level"] == "limit" and a["threshold"] == 315.0 and a["value"] > 315.0
    assert "LIMIT" in a["message"] and "cleared" in a["message"] and "upper rail" in a["message"]


@pytest.mark.e2e  # a store end to end
def test_trends_restart_after_maintenance(campaign):
    t = campaign["store"].query("SELECT * FROM wear_trends WHERE region = 'upper_rail' AND metric = 'p99_um'").to_pylist()[0]
    assert t["since_maintenance_shot_count"] == AFTER_SHOT and t["n_runs"] == 1
    assert "too little data" in t["status"]


@pytest.mark.e2e  # a store end to end
def test_wear_rate_map_restarts_after_maintenance(campaign):
    n = campaign["store"].query("SELECT count(rate_um_per_shot) AS n, max(n_runs) AS m FROM wear_rate_map").to_pylist()[0]
    assert n["n"] == 0 and n["m"] == 1  # one run since the maintenance: no rates yet


def test_limits_file_errors_name_the_field():
    from analytics.errors import ConfigError

    with pytest.raises(ConfigError, match="regions.upper_rail.p99_um"):
        MaintenanceLimits.from_toml("[regions.upper_rail]\np99_um = { watch = 300, warning = 200, limit = 500 }", "x.toml")
    with pytest.raises(ConfigError, match="x.toml"):
        MaintenanceLimits.from_toml("[regions.upper_rail\n", "x.toml")
    ex = MaintenanceLimits.from_toml(open(__import__("pipelines.fleet", fromlist=["x"]).EXAMPLE_LIMITS).read())
    assert ex.levels_for("upper_rail", "p99_um").limit == 500.0


def test_rate_and_straightness_alerts_on_a_known_history():
    """A p99 that grows at 0.1 um/shot, then jumps to 0.5 um/shot (5x its own history), then a
    maintenance; and a side bow that crosses the straightness warning level."""
    from pipelines.fleet import _alerts

    limits = MaintenanceLimits.from_toml("""
[regions.upper_rail]
p99_um = { watch = 1000.0, warning = 2000.0, limit = 3000.0 }
[straightness]
max_abs_side_um = { watch = 500.0, warning = 750.0, limit = 1000.0 }
[rate]
metrics = ["p99_um"]
min_shots = 50
own = { watch = 2.0, warning = 3.0, limit = 5.0 }
fleet = { watch = 2.0, warning = 3.0, limit = 5.0 }
""")
    shots = np.array([0, 200, 400, 600, 800, 1000], float)
    p99 = np.array([0, 20, 40, 60, 160, 5])            # 0.1 um/shot, then 0.5 um/shot, then maintained
    side = np.array([300, 400, 520, 800, 790, 400.0])
    runs = [{"run_id": f"R{int(s)}"} for s in shots]
    obs = {("upper_rail", "p99_um"): p99.astype(float), ("bore", "max_abs_side_um"): side}
    alerts = {(a.metric, a.raised_run_id): a for a in _alerts("X", runs, shots, obs, limits, {("upper_rail", "p99_um"): 0.04})}
    own = alerts[("p99_um_rate_vs_own", "R800")]
    assert own.level == "limit" and own.value == pytest.approx(0.5) and own.threshold == pytest.approx(0.5)
    assert own.status == "cleared" and own.cleared_run_id == "R1000"
    fleet = alerts[("p99_um_rate_vs_fleet", "R200")]  # 0.1 um/shot is 2.5x the fleet's 0.04: watch
    assert fleet.level == "limit" and fleet.max_level == "limit"  # then 0.5 um/shot: 12.5x
    st = alerts[("max_abs_side_um", "R400")]
    assert st.level == "warning" and st.max_level == "warning" and st.threshold == 750.0
    assert st.status == "cleared" and st.cleared_run_id == "R1000"
    assert ("p99_um", "R0") not in alerts  # the level limits are never reached


@pytest.mark.e2e  # a store end to end
def test_steady_wear_with_glints_gives_no_findings_and_no_events(campaign):
    """Issue 12: 9 inspections, 0 to 2,000 shots, 0.8 % specular points, no local change beyond the
    general wear: nothing to report (the old grid gave 49 findings)."""
    q = campaign["store"].query
    assert q(f"SELECT count(*) FROM findings WHERE shot_count <= {SHOTS[-1]}").column(0)[0].as_py() == 0
    assert q("SELECT count(*) FROM events").column(0)[0].as_py() == 0
    # a new bore's summaries are not made by single cells: the rail's max is within noise of zero
    assert q("SELECT max(max_um) FROM region_summary WHERE shot_count = 0").column(0)[0].as_py() < 60.0
