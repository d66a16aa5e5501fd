"""The planner's answers on a simulated launcher at WATCH: the maintenance plan (view, ``bore plan``
and the report's first table) sorted by urgency with the forecasts of the ``wear_trends`` fits;
alerts with their location, acknowledged in the catalog; every run accounted for."""
import json
import math
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from analytics.limits import LEVELS, MaintenanceLimits
from analytics.wear import fit_trend
from pipelines.cli import app
from pipelines.fleet import refresh_launcher
from pipelines.plan import launcher_plan
from pipelines.service import ingest_runs
from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.catalog import Catalog
from storage.store import Store

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


SHOTS = (0, 300, 600, 900)
SCAN = ScanConfig(n_frames=60, points_per_frame=800)


@pytest.fixture(scope="module")
def watch_store(tmp_path_factory, launcher):
    """Four inspections; limits placed so that upper_rail p99 is at WATCH (its warning ahead) and
    lower_rail p99 below watch; plus one refused run of the same launcher (a truncated points file)."""
    root = tmp_path_factory.mktemp("plan")
    paths = [save_run(simulate_run(launcher, sh, np.random.default_rng([5, sh]), SCAN), root / "runs" / f"r{sh}")
             for sh in SHOTS]
    store = Store(root / "store")
    catalog = Catalog(store_root=store.root)
    batch = ingest_runs(paths, store, catalog, refresh=False)
    assert batch.n_failed == 0
    p99 = {r["region"]: r["p99_um"] for r in store.query(
        "SELECT region, p99_um FROM region_summary WHERE shot_count = 900").to_pylist()}
    up, low = p99["upper_rail"], p99["lower_rail"]
    limits_toml = f"""
[regions.upper_rail]
p99_um = {{ watch = {up - 10:.1f}, warning = {up + 60:.1f}, limit = {up + 160:.1f} }}
[regions.lower_rail]
p99_um = {{ watch = {low + 40:.1f}, warning = {low + 100:.1f}, limit = {low + 200:.1f} }}
[straightness]
max_abs_side_um = {{ watch = 5000.0, warning = 7500.0, limit = 10000.0 }}
[rate]
metrics = []
"""
    (store.root / "limits.toml").write_text(limits_toml)  # what bore plan / report / refresh read
    limits = MaintenanceLimits.from_toml(limits_toml, str(store.root / "limits.toml"))
    refresh_launcher(store, "L01", limits)
    from pipelines.service import sync_alerts

    sync_alerts(store, catalog, ["L01"])
    bad = save_run(simulate_run(launcher, 1200, np.random.default_rng(9), SCAN), root / "runs" / "r1200-bad")
    (bad / "points.parquet").write_bytes((bad / "points.parquet").read_bytes()[:300])
    assert ingest_runs([bad], store, catalog, refresh=False).n_failed == 1
    return store, limits, bad


def _nan_eq(a, b, rel=1e-9):
    if a is None or b is None:
        return a is None and b is None
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    if math.isinf(a) or math.isinf(b):
        return a == b
    return a == pytest.approx(b, rel=rel)


def test_plan_at_watch_is_sorted_by_urgency_and_equals_the_wear_trends_fits(watch_store):
    store, limits, _ = watch_store
    rows = launcher_plan(store, "L01")
    assert [(r["region"], r["metric"]) for r in rows][:2] == [("upper_rail", "p99_um"), ("lower_rail", "p99_um")]
    top = rows[0]
    assert (top["level"], top["next_level"], top["shot_count"]) == ("watch", "warning", 900)
    assert [r["urgency"] for r in rows] == list(range(1, len(rows) + 1))
    trends = {(t["region"], t["metric"]): t for t in store.query("SELECT * FROM wear_trends").to_pylist()}
    summ = store.query("SELECT shot_count, p99_um FROM region_summary WHERE region = 'upper_rail' "
                       "ORDER BY shot_count").to_pydict()
    fit = fit_trend(summ["shot_count"], summ["p99_um"])
    for r in rows:
        t = trends[(r["region"], r["metric"])]
        # the limit forecast is wear_trends' own, to the last digit; the rate is the same fit
        for a, b in (("limit_shot_count", "forecast_shot_count"), ("limit_low_shot_count", "forecast_low_shot_count"),
                     ("limit_high_shot_count", "forecast_high_shot_count"), ("rate_um_per_shot", "rate_um_per_shot")):
            assert _nan_eq(r[a], t[b], rel=1e-12), (r["region"], r["metric"], a)
    # watch reached; warning and limit where the wear_trends line reaches them, with the fit's 90 % interval
    t = trends[("upper_rail", "p99_um")]
    assert top["watch_shot_count"] is None or math.isnan(top["watch_shot_count"])
    for lv in ("warning", "limit"):
        thr = top[f"{lv}_um"]
        assert top[f"{lv}_shot_count"] == pytest.approx((thr - t["intercept_um"]) / t["rate_um_per_shot"], rel=1e-9)
        f = fit.forecast(thr, below=False)
        # the fit's 90 % interval, widened by the runs' stated systematic uncertainty (analytics.wear)
        assert top[f"{lv}_low_shot_count"] <= f.shots_low + 1e-6 and top[f"{lv}_high_shot_count"] >= f.shots_high - 1e-6
        assert 900 < top[f"{lv}_low_shot_count"] < top[f"{lv}_shot_count"] < top[f"{lv}_high_shot_count"]
    assert top["warning_shot_count"] < top["limit_shot_count"]
    assert top["next_level_shot_count"] == top["warning_shot_count"]
    # urgency: a higher level first, then the earliest plausible shot count of the next level
    rank = [0 if r["level"] == "none" else LEVELS.index(r["level"]) + 1 for r in rows]
    assert rank == sorted(rank, reverse=True)
    earliest = [max(r["next_level_low_shot_count"], 900) if r["next_level_low_shot_count"] is not None and
                math.isfinite(r["next_level_low_shot_count"]) else math.inf for r in rows if r["level"] == "none"]
    assert earliest == sorted(earliest)
    # the next inspection: no later than the usual interval (300 shots), not before the latest inspection
    for r in rows:
        assert 900 <= r["next_inspection_shot_count"] <= 1200 and r["next_inspection_rule"]
    assert top["next_inspection_shot_count"] == min(1200, 10 * math.floor(max(top["warning_low_shot_count"], 975) / 10))


def test_bore_plan_prints_the_same_rows(watch_store):
    store, _, _ = watch_store
    rows = launcher_plan(store, "L01")
    res = CliRunner().invoke(app, ["plan", "--store", str(store.root)])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    body = [ln for ln in lines if re.match(r"^\d+ ", ln)]
    assert [ln.split()[1:3] for ln in body] == [[r["region"], r["metric"]] for r in rows]
    top = rows[0]
    assert "watch" in body[0] and "reached" in body[0]
    assert (f"{top['warning_shot_count']:.0f} [{top['warning_low_shot_count']:.0f}-"
            f"{top['warning_high_shot_count']:.0f}]") in body[0]
    assert all(len(ln) <= 120 for ln in lines if not ln.startswith("next inspection"))
    assert any(ln.startswith("next inspection: by ") for ln in lines)
    js = CliRunner().invoke(app, ["plan", "--store", str(store.root), "--format", "json"])
    got = json.loads(js.output)
    assert [g["urgency"] for g in got] == [r["urgency"] for r in rows]
    assert got[0]["warning_shot_count"] == top["warning_shot_count"]  # full precision


def test_report_opens_with_the_plan_and_accounts_for_every_run(watch_store, tmp_path):
    store, _, bad = watch_store
    out = tmp_path / "r.html"
    res = CliRunner().invoke(app, ["report", "--store", str(store.root), "--out", str(out)])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert text.index("<h2") == text.index("<h2 id='plan'>Time to act")
    first_table = text.split("Time to act")[1].split("</table>")[0]
    rows = launcher_plan(store, "L01")
    cells = re.findall(r"<tr><td class='num'>(\d+)</td><td>([a-z_]+)</td><td>([a-z_0-9]+)</td>", first_table)
    assert [(int(u), r, m) for u, r, m in cells] == [(x["urgency"], x["region"], x["metric"]) for x in rows]
    top = rows[0]
    assert (f"{top['warning_shot_count']:,.0f} [{top['warning_low_shot_count']:,.0f}-"
            f"{top['warning_high_shot_count']:,.0f}]") in first_table
    assert "Next inspection of L01: <b>by" in text.split("</table>")[0]
    # every trend with an open alert is plotted (the plot's alt text is its title)
    for a in store.query("SELECT region, metric FROM alerts WHERE status = 'open'").to_pylist():
        assert f'alt="{a["region"]} {a["metric"]}: ' in text
    # the refused run: not stored, yet listed under its launcher with its reason naming the file, absolute
    runs = text.split("<h2 id='runs'>")[1].split("Stored inspections")[0]
    assert "L01-001200-a" in runs and "L01-001200-a" not in text.split("Stored inspections")[1]
    assert "refused: bad input" in runs and str((bad / "points.parquet").absolute()) in runs
    assert "were not ingested" in text.split("Time to act")[0]


def test_failed_runs_keep_their_launcher_in_bore_runs(watch_store):
    store, _, bad = watch_store
    res = CliRunner().invoke(app, ["runs", "--store", str(store.root), "--launcher", "L01", "--format", "json"])
    got = {r["run_id"]: r for r in json.loads(res.output)}
    assert len(got) == 5
    row = got["L01-001200-a"]
    assert row["status"] == "failed" and row["launcher_id"] == "L01" and row["shot_count"] == 1200
    assert row["outcome"] == "refused: bad input" and str(bad.absolute()) in row["reason"]


def test_alerts_carry_their_location_and_are_acknowledged(watch_store, tmp_path):
    store, _, _ = watch_store
    (a,) = store.query("SELECT * FROM alerts WHERE region = 'upper_rail' AND metric = 'p99_um'").to_pylist()
    (worst,) = store.query("SELECT frame, z_mm, s_mm FROM deviation WHERE run_id = ? AND region = 'upper_rail' "
                           "ORDER BY deviation_um DESC LIMIT 1", [a["run_id"]]).to_pylist()
    assert (a["frame"], a["z_mm"], a["s_mm"]) == (worst["frame"], worst["z_mm"], worst["s_mm"])
    listed = CliRunner().invoke(app, ["alerts", "--store", str(store.root), "--format", "json"])
    (row,) = [r for r in json.loads(listed.output) if r["metric"] == "p99_um" and r["region"] == "upper_rail"]
    assert row["z_mm"] == a["z_mm"] and row["acknowledged"] == ""
    ack = CliRunner().invoke(app, ["alerts", "ack", str(row["alert_id"]), "--note", "grinding booked at 1,100 shots",
                                   "--by", "planner", "--store", str(store.root)])
    assert ack.exit_code == 0 and "acknowledged by planner" in ack.output
    again = json.loads(CliRunner().invoke(app, ["alerts", "--store", str(store.root), "--format", "json"]).output)
    assert [r["acknowledged"] for r in again if r["alert_id"] == row["alert_id"]] == \
        ["planner: grinding booked at 1,100 shots"]
    out = tmp_path / "r.html"
    CliRunner().invoke(app, ["report", "--store", str(store.root), "--out", str(out)])
    alerts_html = out.read_text().split("Open alerts")[1].split("Latest deviation map")[0]
    assert "grinding booked at 1,100 shots" in alerts_html and "href='#crop-A" in alerts_html
    assert f"z {a['z_mm']:,.0f} mm, s {a['s_mm']:.1f} mm, frame {a['frame']}" in alerts_html
    assert "id='crop-A" in out.read_text()
    bad = CliRunner().invoke(app, ["alerts", "ack", "999", "--note", "x", "--store", str(store.root)])
    assert bad.exit_code == 2 and "no alert 999" in bad.output
