"""A launcher's refresh is robust to any history (issue 11, item 4): runs of several design profiles,
profile widths or contour bin widths are stored and refreshed, each comparable epoch with its own
trends (pipelines/epochs.py); one launcher's refresh failure never stops another's and is one line
naming it, the stored runs intact (pipelines/freshness.py)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from analytics.profile import BoreProfile
from pipelines import freshness
from pipelines.cli import app
from pipelines.epochs import profile_sha256
from sensors.profiles import rail_insulator_profile
from sensors.simulator import LauncherModel, ScanConfig, save_run, simulate_run
from storage.store import Store

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


SMALL = ScanConfig(n_frames=60, points_per_frame=600)
ROOT = Path(__file__).resolve().parents[1]


def cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def rows(store, sql):
    return json.loads(cli("query", "--store", store, "--format", "json", sql).stdout)


def _run(model, shots, out, seed):
    return save_run(simulate_run(model, shots, np.random.default_rng(seed), SMALL), out)


#: the second run of L01 differs from the first by: (profile, pipeline config)
CASES = {
    "another design profile": (rail_insulator_profile("convex-R80-w44", width_mm=44, rail_radius_mm=80,
                                                      apex_height_mm=36, convex=True), None),
    # same name, other width: the geometry tells the epochs apart, not the name
    "another profile width": (rail_insulator_profile("concave-R60-w50", width_mm=46), None),
    "bin_mm 2.0": (None, {"deviation": {"bin_mm": 2.0}}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_run_of_another_epoch_is_stored_and_every_launcher_refreshed(case, tmp_path, launcher, profile):
    doc, config = CASES[case]
    store = tmp_path / "store"
    first = _run(launcher, 0, tmp_path / "a" / "L01-000000-a", 1)
    assert cli("ingest", first, "--store", store).exit_code == 0
    other = LauncherModel.build("L01", BoreProfile.from_dict(doc), seed=11, bore_length_mm=2000.0) if doc else launcher
    second = _run(other, 300, tmp_path / "b" / "L01-000300-a", 2)
    l02 = _run(LauncherModel.build("L02", profile, seed=12, bore_length_mm=2000.0), 300, tmp_path / "b" / "L02-000300-a", 3)
    args = ["ingest", second, l02, "--store", store]
    if config:
        (tmp_path / "config.json").write_text(json.dumps(config))
        args += ["--config", tmp_path / "config.json"]
    r = cli(*args)
    assert r.exit_code == 0, r.output
    assert "unexpected" not in r.output and "Traceback" not in r.output
    assert "launcher L01: 28 trends" in r.stdout and "2 comparable epochs" in r.stdout and "launcher L02: 28 trends" in r.stdout
    epochs = rows(store, "SELECT * FROM epochs WHERE launcher_id = 'L01' ORDER BY first_shot_count")
    assert [(e["n_runs"], e["current"], e["first_run_id"]) for e in epochs] == \
        [(1, False, "L01-000000-a"), (1, True, "L01-000300-a")]
    if doc:
        assert epochs[1]["profile_sha256"] == profile_sha256(doc) != epochs[0]["profile_sha256"]
    else:
        assert (epochs[0]["bin_mm"], epochs[1]["bin_mm"]) == (1.0, 2.0)
    # wear_trends: the current epoch's, one row per region and metric; epoch_trends: every epoch's
    trends = rows(store, "SELECT epoch, n_runs, current_epoch FROM wear_trends WHERE launcher_id = 'L01'")
    assert len(trends) == 28 and {(t["epoch"], t["n_runs"], t["current_epoch"]) for t in trends} == \
        {(epochs[1]["epoch"], 1, True)}
    per_epoch = rows(store, "SELECT epoch, count(*) AS n FROM epoch_trends WHERE launcher_id = 'L01' GROUP BY epoch")
    assert sorted((p["epoch"], p["n"]) for p in per_epoch) == sorted((e["epoch"], 28) for e in epochs)
    assert rows(store, "SELECT count(*) AS n FROM findings WHERE launcher_id = 'L01'")[0]["n"] == 0  # nothing comparable
    assert rows(store, "SELECT count(*) AS n FROM wear_trends WHERE launcher_id = 'L02'")[0]["n"] == 28
    assert not any(s["stale"] for s in rows(store, "SELECT * FROM fleet_status"))
    r = cli("refresh", "--store", store)
    assert r.exit_code == 0, r.output
    assert "launcher L01" in r.stdout and "launcher L02" in r.stdout


def test_change_detection_pairs_comparable_runs_only(tmp_path, launcher):
    """Runs at 0 (bin 1), 300 (bin 2), 600 (bin 1) shots: the 600-shot run is compared with the 0-shot
    one (its epoch's previous run), never with the 300-shot one; the wear-rate map is the current
    epoch's."""
    store = tmp_path / "store"
    (tmp_path / "bin2.json").write_text(json.dumps({"deviation": {"bin_mm": 2.0}}))
    assert cli("ingest", _run(launcher, 0, tmp_path / "r" / "L01-000000-a", 1), "--store", store).exit_code == 0
    assert cli("ingest", _run(launcher, 300, tmp_path / "r" / "L01-000300-a", 2), "--store", store,
               "--config", tmp_path / "bin2.json").exit_code == 0
    r = cli("ingest", _run(launcher, 600, tmp_path / "r" / "L01-000600-a", 3), "--store", store)
    assert r.exit_code == 0, r.output
    pairs = {(f["previous_run_id"], f["run_id"]) for f in rows(store, "SELECT * FROM findings")}
    assert pairs <= {("L01-000000-a", "L01-000600-a")}
    trends = rows(store, "SELECT n_runs, since_maintenance_shot_count, epoch FROM wear_trends WHERE metric = 'p99_um'")
    assert {t["n_runs"] for t in trends} == {2} and {t["epoch"].endswith("bin_mm=1") for t in trends} == {True}
    cells = rows(store, "SELECT DISTINCT epoch FROM wear_rate_map")
    assert [c["epoch"] for c in cells] == [trends[0]["epoch"]]


def test_one_launchers_refresh_failure_never_stops_another(tmp_path, launcher, profile, monkeypatch):
    store = tmp_path / "store"
    runs = [_run(launcher, 300, tmp_path / "r" / "L01-000300-a", 1),
            _run(LauncherModel.build("L02", profile, seed=12, bore_length_mm=2000.0), 300,
                 tmp_path / "r" / "L02-000300-a", 2)]
    real = freshness.compute_launcher

    def broken(store_, launcher_id, *a, **kw):
        if launcher_id == "L01":
            raise RuntimeError("boom in the trends")
        return real(store_, launcher_id, *a, **kw)
    monkeypatch.setattr(freshness, "compute_launcher", broken)
    r = cli("ingest", *runs, "--store", store)
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output + r.stderr
    failed = [line for line in r.stderr.splitlines() if "FAILED" in line]
    assert failed == ["FAILED launcher L01: fleet refresh failed: unexpected RuntimeError: boom in the trends; its "
                      "stored runs are intact and its trends are marked stale ('bore refresh --launcher L01' retries)"]
    assert "launcher L02: 28 trends" in r.stdout and "2 ingested, 0 failed, 1 launcher refresh(es) failed" in r.stdout
    assert [x["run_id"] for x in rows(store, "SELECT run_id FROM runs ORDER BY 1")] == ["L01-000300-a", "L02-000300-a"]
    assert rows(store, "SELECT launcher_id, count(*) AS n FROM wear_trends GROUP BY 1") == [{"launcher_id": "L02", "n": 28}]
    status = {s["launcher_id"]: s for s in rows(store, "SELECT * FROM fleet_status")}
    assert status["L01"]["stale"] and status["L01"]["state"] == "failed" and not status["L02"]["stale"]
    assert "boom in the trends" in status["L01"]["stale_reason"]
    # the reads say so
    q = cli("query", "--store", store, "SELECT * FROM wear_trends")
    assert q.exit_code == 0 and "launcher L01 are stale: the last refresh failed" in q.stderr
    assert "L02" not in q.stderr
    # a failure on exactly these runs is not redone by every command, but on demand
    assert freshness.needs_refresh(status["L01"]) is False
    r = cli("refresh", "--store", store)
    assert r.exit_code == 1 and "FAILED launcher L01" in r.stderr and "launcher L02: 28 trends" in r.stdout
    monkeypatch.setattr(freshness, "compute_launcher", real)
    r = cli("refresh", "--store", store)
    assert r.exit_code == 0, r.output
    assert not any(s["stale"] for s in rows(store, "SELECT * FROM fleet_status"))
    assert cli("query", "--store", store, "SELECT * FROM wear_trends").stderr == ""


def test_stale_fleet_is_redone_by_the_next_command(tmp_path, launcher, profile):
    """A refresh killed half-way (state 'refreshing', its process gone) and a batch stored with
    --no-refresh: both are stale, said so, and redone by the next ingest (of any launcher) or report."""
    store = tmp_path / "store"
    assert cli("ingest", _run(launcher, 0, tmp_path / "r" / "L01-000000-a", 1), "--store", store).exit_code == 0
    r = cli("ingest", _run(launcher, 300, tmp_path / "r" / "L01-000300-a", 2), "--store", store, "--no-refresh")
    assert r.exit_code == 0
    [s] = rows(store, "SELECT * FROM fleet_status")
    assert s["stale"] and s["runs_changed"] and "1 covered, 2 stored" in s["stale_reason"]
    assert "launcher L01 are stale" in cli("query", "--store", store, "SELECT * FROM alerts").stderr
    assert cli("query", "--store", store, "SELECT * FROM runs").stderr == ""  # not a fleet view: nothing said
    # the report refreshes first
    r = cli("report", "--launcher", "L01", "--store", store, "--out", tmp_path / "r.html")
    assert r.exit_code == 0, r.output
    assert "STALE" not in (tmp_path / "r.html").read_text()
    assert rows(store, "SELECT n_runs FROM wear_trends WHERE metric = 'p99_um' LIMIT 1") == [{"n_runs": 2}]
    # a refresh that died half-way: its state says 'refreshing', by a process of this host that is gone
    dead = dead_owner()
    table = freshness._state("L01", "refreshing", freshness._now())
    Store(store).write_fleet({"fleet_state": table.set_column(table.schema.get_field_index("owner"), "owner",
                                                              pa.array([dead]))}, "L01")
    [s] = freshness.fleet_status(Store(store))
    assert s["stale"] and f"by {dead} and has not finished" in s["stale_reason"]
    assert freshness.needs_refresh(s)
    assert not freshness.needs_refresh(dict(s, owner="another-host:1:1"))  # can't tell: within its lease
    assert freshness.needs_refresh(dict(s, owner="another-host:1:1",
                                        started_at=freshness._now() - 2 * freshness.REFRESH_LEASE))
    # the next ingest, of another launcher, redoes it
    r = cli("ingest", _run(LauncherModel.build("L02", profile, seed=12, bore_length_mm=2000.0), 0,
                           tmp_path / "r" / "L02-000000-a", 3), "--store", store)
    assert r.exit_code == 0, r.output
    assert "launcher L02: 28 trends" in r.stdout and "launcher L01: 28 trends" in r.stdout
    assert not any(s["stale"] for s in rows(store, "SELECT * FROM fleet_status"))


def dead_owner() -> str:
    """The owner text of a process of this host that has ended."""
    code = "from storage.lease import this_owner; print(this_owner())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    return out.stdout.strip()
