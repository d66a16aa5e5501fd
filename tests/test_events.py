"""Issue 12: events apart from wear. A 5 mm foreign body appearing at one inspection of a campaign is
one event (kind, place, depth, first run, gone at the next) with its own alert, and it does not move
the region's wear rates; the same campaign without it is the reference."""
import numpy as np
import pytest

from sensors.simulator import LauncherModel, ScanConfig, default_foreign_body, save_run, simulate_run
from storage.store import Store
from tests.helpers import ingest_ok

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


SHOTS = (0, 500, 1000, 1500, 2000)
FB_SHOT = 1000
DEPTH_TOL_UM = 50.0
RATE_TOL = 0.05


@pytest.fixture(scope="module")
def stores(tmp_path_factory, profile):
    model = LauncherModel.build("E01", profile, seed=21, bore_length_mm=2000.0, n_pits=0)
    scan = ScanConfig(n_frames=120)
    fb = default_foreign_body(model, scan)
    root = tmp_path_factory.mktemp("events")
    out = {}
    for name in ("with", "without"):
        store = Store(root / name / "store")
        for i, sh in enumerate(SHOTS):
            sim = simulate_run(model, sh, np.random.default_rng([8, sh]), scan,
                               foreign_body=fb if (name == "with" and sh == FB_SHOT) else None)
            ingest_ok(save_run(sim, root / name / "runs" / sim.meta["run_id"]), store, refresh=i == len(SHOTS) - 1)
        out[name] = store
    return out, fb


def test_a_foreign_body_is_one_event_with_its_place_depth_and_history(stores):
    (s, fb) = stores[0]["with"], stores[1]
    rows = s.query("SELECT * FROM events").to_pylist()
    assert len(rows) == 1
    e = rows[0]
    assert e["kind"] == "deposit" and e["region"] == "left_insulator"
    assert abs(e["deviation_um"] + 1000 * fb.height_mm) <= DEPTH_TOL_UM
    assert abs(e["z_mm"] - fb.z_mm) <= 6.0 and abs(e["s_mm"] - fb.s_mm) <= 2.0
    assert e["z_min_mm"] <= fb.z_mm - 0.4 * fb.length_z_mm and e["z_max_mm"] >= fb.z_mm + 0.4 * fb.length_z_mm
    assert e["first_shot_count"] == FB_SHOT and e["n_runs_seen"] == 1
    assert not e["persists"] and e["cleared_shot_count"] == 1500
    alerts = s.query("SELECT * FROM alerts WHERE kind = 'event'").to_pylist()
    assert len(alerts) == 1 and alerts[0]["status"] == "cleared" and "foreign body" in alerts[0]["message"]
    # an event, not two wear/deposit findings (its appearance and its removal)
    assert s.query("SELECT count(*) FROM findings").column(0)[0].as_py() == 0
    assert stores[0]["without"].query("SELECT count(*) FROM events").column(0)[0].as_py() == 0


@pytest.mark.parametrize("metric", ["mean_um", "p01_um", "min_um"])
def test_the_event_does_not_move_the_region_wear_rate(stores, metric):
    rate = {}
    for name, store in stores[0].items():
        rate[name] = store.query("SELECT rate_um_per_shot FROM wear_trends WHERE region = 'left_insulator' "
                                 "AND metric = ?", [metric]).column(0)[0].as_py()
    assert rate["without"] < 0  # deposits build up on the insulator: a real rate to compare
    assert abs(rate["with"] / rate["without"] - 1) < RATE_TOL, rate
    # the run with the body: its min is the deposit, not the body
    mins = stores[0]["with"].query("SELECT min_um FROM region_summary WHERE region = 'left_insulator' "
                                   "AND shot_count = ?", [FB_SHOT]).column(0)[0].as_py()
    assert mins > -500.0
