"""Issue 19 item 2: the event rule holds on runs of any length the door accepts and at a run's first and
last frames. A 5 mm foreign body on a 20-, 60- or 120-frame run, at its start, middle or end, is one
event alert and no limit alert, and the region summaries with and without it differ by < 1 um; on the
demo's 60-frame campaign the body is one event alert and no ``min_um`` LIMIT alert (it was one, at
-5,003.5 um: a bin seen only on the body had the body as its level, and an occluded sector split the
body into two events)."""
from __future__ import annotations

import numpy as np
import pytest

from analytics.bins import ContourBins
from analytics.deviation import DeviationGrid
from analytics.events import EventConfig, flag_events, general_level, run_events
from pipelines.demo import run_demo
from sensors.simulator import ForeignBody, LauncherModel, ScanConfig, default_foreign_body, save_run, simulate_run
from storage.store import Store
from tests.helpers import ingest_ok

SUMMARY_TOL_UM = 1.0  # the bound: the body does not move a region summary
METRICS = ("mean_um", "p01_um", "p99_um", "min_um", "max_um")
SHOTS = 600


# ---------------------------------------------------------------------------- the rule on a grid
def _grid(dense: np.ndarray, bins: ContourBins) -> DeviationGrid:
    f, b = np.nonzero(np.isfinite(dense))
    return DeviationGrid(f, b, dense[f, b], np.full(f.size, 8), bins, dense.shape[0],
                         spread_um=np.full(f.size, 5.0))


@pytest.mark.parametrize("n_frames", [3, 8, 20, 60])
@pytest.mark.parametrize("where", ["start", "middle", "end"])
def test_a_body_is_one_event_whatever_the_run_length(profile, n_frames, where):
    """A body of 5 frames x 10 bins (all frames of a shorter run) with an occluded sector of 2 bins
    through it and one bin measured only on the body (as the demo's run had) is one event: every
    body cell is flagged, none other."""
    bins = ContourBins.for_profile(profile, 1.0)
    rng = np.random.default_rng([n_frames, len(where)])
    dense = rng.normal(0.0, 5.0, (n_frames, bins.n_bins))
    lo = {"start": 0, "middle": max((n_frames - 5) // 2, 0), "end": max(n_frames - 5, 0)}[where]
    rows = slice(lo, min(lo + 5, n_frames))
    body = np.zeros(dense.shape, bool)
    body[rows, 82:92] = True
    dense[body] = -5000.0 + rng.normal(0.0, 5.0, body.sum())
    dense[:, 87:89] = np.nan       # occluded in every frame
    dense[:, 89] = np.nan          # seen only where the body lifts the surface out of the sector
    dense[rows, 89] = -5000.0
    body[:, 87:89] = False
    grid = flag_events(_grid(dense, bins), EventConfig())
    flagged = np.zeros(dense.shape, bool)
    flagged[grid.frame_pos[grid.event], grid.bin[grid.event]] = True
    assert (flagged == body).all(), (np.argwhere(flagged != body)[:5], n_frames, where)
    ev = grid.dense(grid.event.astype(float)) > 0
    level = np.nan_to_num(np.nanmedian(grid.dense(where=grid.usable), axis=0))
    events = run_events(np.arange(n_frames) * 6.0, grid.dense(), ev, level, bins, 6.0)
    assert len(events) == 1 and events[0].kind == "deposit" and abs(events[0].depth_um + 5000) < 50


@pytest.mark.e2e  # a store end to end
def test_the_level_of_a_normal_run_is_its_block_medians(profile):
    """The contour check replaces no level of a run without a feature (a worn rail's level across
    the rail stays its own): the general level equals the plain block medians."""
    bins = ContourBins.for_profile(profile, 1.0)
    rng = np.random.default_rng(5)
    u = np.linspace(-1, 1, bins.n_bins)
    dense = 600.0 * (1 - u ** 2)[None, :] * np.linspace(1.0, 0.5, 60)[:, None] + rng.normal(0, 8, (60, bins.n_bins))
    cfg = EventConfig()
    assert np.array_equal(general_level(dense, cfg.window_frames, bins, cfg), general_level(dense, cfg.window_frames))


# ---------------------------------------------------------------------------- simulated runs, ingested
@pytest.fixture(scope="module")
def model(profile):
    return LauncherModel.build("E19", profile, seed=19, bore_length_mm=2000.0)


def _ingested(root, model, scan, body):
    sim = simulate_run(model, SHOTS, np.random.default_rng([19, scan.n_frames]), scan, foreign_body=body)
    store = Store(root / "store")
    ingest_ok(save_run(sim, root / "runs" / sim.meta["run_id"]), store)
    return store


def _summary(store) -> dict:
    return {r["region"]: r for r in store.query("SELECT * FROM region_summary").to_pylist()}


@pytest.fixture(scope="module")
def without_body(tmp_path_factory, model):
    return {n: _ingested(tmp_path_factory.mktemp(f"nobody{n}"), model, ScanConfig(n_frames=n), None)
            for n in (20, 60, 120)}


@pytest.mark.slow
@pytest.mark.parametrize("n_frames", [20, 60, 120])
@pytest.mark.parametrize("where", ["start", "middle", "end"])
def test_a_foreign_body_on_a_short_run_is_an_event_not_a_limit(tmp_path, model, without_body, n_frames, where):
    scan = ScanConfig(n_frames=n_frames)
    fb = default_foreign_body(model, scan)
    half = 0.5 * fb.length_z_mm
    z_first, z_last = scan.z_start_mm, scan.z_start_mm + scan.step_mm * (n_frames - 1)
    z = {"start": z_first + half - 2.0, "middle": 0.5 * (z_first + z_last), "end": z_last - half + 2.0}[where]
    store = _ingested(tmp_path, model, scan, ForeignBody(fb.s_mm, z))
    ref = without_body[n_frames]
    alerts = store.query("SELECT kind, level, region, metric, value FROM alerts").to_pylist()
    events = [a for a in alerts if a["kind"] == "event"]
    assert len(events) == 1 and events[0]["region"] == "left_insulator", alerts
    others = sorted((a["kind"], a["level"], a["region"], a["metric"]) for a in alerts if a["kind"] != "event")
    ref_alerts = ref.query("SELECT kind, level, region, metric FROM alerts").to_pylist()
    assert others == sorted((a["kind"], a["level"], a["region"], a["metric"]) for a in ref_alerts), alerts
    assert not [a for a in alerts if a["level"] == "limit"], alerts
    assert store.query("SELECT count(*) FROM events").column(0)[0].as_py() == 1
    got, want = _summary(store), _summary(ref)
    assert sorted(got) == sorted(want)
    diff = {(r, m): abs(got[r][m] - want[r][m]) for r in got for m in METRICS}
    assert max(diff.values()) < SUMMARY_TOL_UM, {k: v for k, v in diff.items() if v >= SUMMARY_TOL_UM}


@pytest.mark.slow
def test_the_demo_campaign_shows_the_body_as_one_event_and_no_limit(tmp_path):
    """The demo's own output (60 frames, as ``make demo`` ran it when the body became a min_um LIMIT
    alert): its alerts view has one event alert and no alert from the body's depth."""
    lines: list[str] = []
    run_demo(tmp_path / "demo", frames=60, seed=0, dagster=False, echo=lines.append)
    store = Store(tmp_path / "demo" / "store")
    alerts = store.query("SELECT kind, level, region, metric, value FROM alerts WHERE status = 'open'").to_pylist()
    assert len([a for a in alerts if a["kind"] == "event"]) == 1, alerts
    assert not [a for a in alerts if a["kind"] != "event" and a["value"] is not None and a["value"] < -1000], alerts
    assert not [a for a in alerts if a["level"] == "limit"], alerts
