"""The planner's report and the issue-5 commands, end to end on a small simulated store."""
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from analytics.attitude import attitude_deviation_um, test_accuracy_um as rss_um
from pipelines.cli import app
from sensors.simulator import ScanConfig, default_foreign_body, save_run, simulate_run


pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


@pytest.fixture(scope="module")
def small_store(tmp_path_factory, launcher):
    scan = ScanConfig(n_frames=60, points_per_frame=800)
    root = tmp_path_factory.mktemp("report")
    for sh in (0, 300, 600):
        fb = default_foreign_body(launcher, scan) if sh == 600 else None
        sim = simulate_run(launcher, sh, np.random.default_rng(sh), scan, foreign_body=fb)
        save_run(sim, root / "runs" / sim.meta["run_id"])
    res = CliRunner().invoke(app, ["ingest", str(root / "runs"), "--store", str(root / "store")])
    assert res.exit_code == 0, res.output
    assert "open alert(s)" in res.output
    return root


def test_report_is_self_contained_with_alerts_first(small_store, tmp_path):
    out = tmp_path / "r.html"
    res = CliRunner().invoke(app, ["report", "--launcher", "L01", "--out", str(out), "--store", str(small_store / "store")])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert not re.search(r"""(src|href)=["']?(https?:|//|file:)""", text)
    assert text.count("data:image/png;base64,") >= 5
    order = [text.index(h) for h in ("Time to act", "Open alerts", "Latest deviation map", "Cross-section",
                                     "Changes since the previous inspection", "Events (", "Wear trends", "Straightness",
                                     "Bore height and width", "Where it wears", "Every inspection run", "Cleared alerts")]
    assert order == sorted(order)
    # the 5 mm foreign body of the last run: an event on the left insulator with its own open alert,
    # not a wear finding and not a trend (issue 12), located and cropped like the alerts
    assert "left insulator: foreign body" in text and "WARNING" in text.upper() and "EXAMPLE limits" in text
    events = text.split("<h2>Events (1)</h2>")[1].split("Wear trends")[0]
    assert "deposit" in events and "left_insulator" in events and "href='#crop-" in events
    assert "deposit" not in text.split("Changes since the previous inspection")[1].split("<h2>Events")[0]


def test_report_of_an_unknown_launcher_is_one_line(small_store, tmp_path):
    res = CliRunner().invoke(app, ["report", "--launcher", "NOPE", "--store", str(small_store / "store")])
    assert res.exit_code == 2 and "NOPE" in res.output and "Traceback" not in res.output


def test_refresh_with_a_bad_limits_file_names_it(small_store, tmp_path):
    bad = tmp_path / "limits.toml"
    bad.write_text("[regions.upper_rail]\np99_um = { watch = 1 }\n")
    res = CliRunner().invoke(app, ["refresh", "--store", str(small_store / "store"), "--limits", str(bad)])
    assert res.exit_code == 2 and "limits.toml" in res.output and "regions.upper_rail.p99_um" in res.output


def test_repeatability_without_repeats_says_so(small_store):
    res = CliRunner().invoke(app, ["repeatability", "--launcher", "L01", "--store", str(small_store / "store")])
    assert res.exit_code == 1 and "two or more inspections" in res.output


def test_eq29_root_sum_square_and_the_attitude_command():
    assert rss_um(3.0, 4.0) == pytest.approx(5.0)
    att = attitude_deviation_um(5.0, 150.0, 40.0)
    assert rss_um(10.0, att) == pytest.approx(np.hypot(10.0, 22.2), abs=0.05)
    with pytest.raises(ValueError):
        rss_um(-1.0)
    res = CliRunner().invoke(app, ["attitude", "--lift-mm", "0,5"])
    assert res.exit_code == 0 and "test_accuracy_um" in res.output and "eq. 29" in res.output


def test_the_bore_size_has_its_views_trends_alerts_and_section(small_store, tmp_path):
    """Issue 18: the bore's height and width come out of every run as figures of their own."""
    from storage.open import open_store

    store = open_store(str(small_store / "store"))
    got = store.query("SELECT shot_count, measure, design_mm, p50_dev_um, n_cells FROM size_summary "
                      "ORDER BY shot_count, measure").to_pylist()
    assert [(r["shot_count"], r["measure"]) for r in got] == [(s, m) for s in (0, 300, 600) for m in ("height", "width")]
    h = [r for r in got if r["measure"] == "height"]
    assert h[0]["design_mm"] == pytest.approx(75.0, abs=5.0) and all(r["n_cells"] > 1000 for r in got)
    assert abs(h[0]["p50_dev_um"]) < 10 < h[2]["p50_dev_um"], "no wear at 0 shots, both rails' wear at 600"
    cells = store.query("SELECT count(*) AS n, min(height_mm) AS lo, max(x_mm) AS x FROM bore_height").to_pylist()[0]
    assert cells["n"] > 3000 and cells["lo"] > 60 and cells["x"] < 25
    assert store.query("SELECT count(*) AS n FROM bore_width WHERE width_dev_um < -4000").to_pylist()[0]["n"] > 0
    trends = store.query("SELECT metric FROM wear_trends WHERE region = 'bore' AND metric LIKE 'height%'").to_pylist()
    assert {t["metric"] for t in trends} >= {"height_change_um", "height_mean_change_um"}
    limits = tmp_path / "limits.toml"
    limits.write_text("[size]\nheight_change_um = { watch = 1.0, warning = 5000.0, limit = 9000.0 }\n")
    cli = CliRunner()
    try:
        res = cli.invoke(app, ["refresh", "--store", str(small_store / "store"), "--limits", str(limits)])
        assert res.exit_code == 0, res.output
        a = store.query("SELECT * FROM alerts WHERE region = 'bore' AND metric = 'height_change_um'").to_pylist()
        assert len(a) == 1 and a[0]["status"] == "open" and a[0]["z_mm"] is not None and a[0]["s_mm"] is not None
        assert "the bore's size: height opened" in a[0]["message"]
        out = tmp_path / "r.html"
        res = cli.invoke(app, ["report", "--launcher", "L01", "--out", str(out), "--store", str(small_store / "store")])
        assert res.exit_code == 0, res.output
        section = out.read_text().split("Bore height and width</h2>")[1].split("<h2")[0]
        assert "height_dev_um" in section and "width_dev_um" in section and "height_change_um" in section
        assert section.count("data:image/png;base64,") >= 2
    finally:
        assert cli.invoke(app, ["refresh", "--store", str(small_store / "store")]).exit_code == 0
