"""The planner's report and the issue-5 commands, end to end on a small simulated store."""
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from analytics.attitude import attitude_deviation_um, test_accuracy_um as rss_um
from pipelines.cli import app
from sensors.simulator import ScanConfig, default_foreign_body, save_run, simulate_run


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
                                     "Where it wears", "Every inspection run", "Cleared alerts")]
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
