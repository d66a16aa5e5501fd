"""The pose uncertainty end to end (issue 18 item 5): a registration that states it (known values
given here; today's registration states none) fills the stored uncertainty columns, the fleet's
trends, plan, alerts and findings, and the planner's report; one that states none leaves them NULL."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from typer.testing import CliRunner

from pipelines import processing
from pipelines.cli import app
from sensors.simulator import Pit, ScanConfig, save_run, simulate_run
from storage.open import open_store

TY_U95, SPLIT = 14.0, 9.0


pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


def _stating(register):
    def run(run, config):
        reg = register(run, config)
        f = reg.n_frames
        return dataclasses.replace(reg, tx_u95_um=np.full(f, 4.0), ty_u95_um=np.full(f, TY_U95),
                                   roll_u95_rad=np.full(f, 0.1e-3), ty_split_bound_um=np.full(f, SPLIT))
    return run


@pytest.fixture(scope="module")
def stores(tmp_path_factory, launcher, profile):
    """Four runs, 0-1,800 shots, a pit born at 1,500 (a finding of the last), ingested with a
    registration that states a known uncertainty (``stated``)."""
    scan = ScanConfig(n_frames=60, points_per_frame=800)
    seg = profile.segments[profile.rails["upper_rail"].segment]
    pit = Pit(s_mm=seg.s0_mm + 0.37 * seg.length_mm, z_mm=scan.z_start_mm + 151.3, born_shot=1500, depth_mm=0.3,
              sigma_s_mm=1.5, sigma_z_mm=8.0, mature_shots=1)
    root = tmp_path_factory.mktemp("unc")
    for sh in (0, 600, 1200, 1800):
        sim = simulate_run(launcher, sh, np.random.default_rng(sh + 1), scan, extra_pits=(pit,) if sh == 1800 else ())
        save_run(sim, root / "runs" / sim.meta["run_id"])
    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(processing, "register_run", _stating(processing.register_run))
        res = CliRunner().invoke(app, ["ingest", str(root / "runs"), "--store", str(root / "stated")])
        assert res.exit_code == 0, res.output
    finally:
        mp.undo()
    return root


def test_stored_columns_and_fleet_carry_the_uncertainty(stores):
    store = open_store(str(stores / "stated"))
    dev = store.query("SELECT count(*) AS n, count(u95_um) AS k, min(u95_um) AS lo, "
                      "max(u95_um) AS hi FROM deviation").to_pylist()[0]
    assert dev["n"] == dev["k"] > 0 and 0 < dev["lo"] <= dev["hi"] < 100
    rs = {r["region"]: r for r in store.query("SELECT region, avg(systematic_u95_um) AS s, avg(mean_u95_um) AS u "
                                              "FROM region_summary GROUP BY region").to_pylist()}
    assert rs["upper_rail"]["s"] > 0.8 * SPLIT and rs["left_insulator"]["s"] < 0.1 * SPLIT
    assert all(r["u"] >= r["s"] for r in rs.values())
    p = store.query("SELECT max(ty_split_bound_um) AS b, count(arch_u95_um) AS a FROM poses, straightness "
                    "WHERE poses.run_id = straightness.run_id").to_pylist()[0]
    assert p["b"] == SPLIT and p["a"] > 0
    tr = store.query("SELECT * FROM wear_trends WHERE region = 'upper_rail' AND metric = 'mean_um'").to_pylist()[0]
    assert tr["systematic_u95_um"] == pytest.approx(rs["upper_rail"]["s"], rel=0.2)
    assert tr["rate_systematic_um_per_shot"] > 0 and tr["value_u95_um"] >= tr["systematic_u95_um"]
    # (the bore size's metrics state no pose uncertainty: they do not depend on the pose)
    plan = store.query("SELECT value_u95_um FROM maintenance_plan WHERE metric NOT LIKE 'height%' "
                       "AND metric NOT LIKE 'width%'").to_pylist()
    assert plan and all(r["value_u95_um"] is not None for r in plan)
    alerts = store.query("SELECT kind, value_u95_um, message FROM alerts WHERE kind = 'level' "
                         "AND metric NOT LIKE 'height%' AND metric NOT LIKE 'width%'").to_pylist()
    assert alerts and all(a["value_u95_um"] is not None and "+- " in a["message"] for a in alerts)
    f = store.query("SELECT depth_u95_um, significant, depth_um FROM findings ORDER BY depth_um DESC").to_pylist()
    assert f and all(r["depth_u95_um"] is not None and r["significant"] is not None for r in f)
    assert f[0]["depth_um"] > 200 and f[0]["significant"] and 10 < f[0]["depth_u95_um"] < 100, f[0]


def test_report_shows_the_uncertainty(stores, tmp_path):
    out = tmp_path / "r.html"
    res = CliRunner().invoke(app, ["report", "--launcher", "L01", "--out", str(out), "--store", str(stores / "stated")])
    assert res.exit_code == 0, res.output
    text = out.read_text()
    assert "&plusmn;" in text and "95 % uncertainty" in text


def test_a_registration_stating_none_stores_null(stores, tmp_path):
    """A per-frame refinement (refine = "wear") states no pose uncertainty: nothing downstream does."""
    cfg = tmp_path / "wear.json"
    cfg.write_text('{"registration": {"refine": "wear"}}')
    res = CliRunner().invoke(app, ["ingest", str(stores / "runs"), "--store", str(tmp_path / "plain"),
                                   "--config", str(cfg)])
    assert res.exit_code == 0, res.output
    store = open_store(str(tmp_path / "plain"))
    assert store.query("SELECT count(u95_um) AS k FROM deviation").to_pylist()[0]["k"] == 0
    assert store.query("SELECT count(mean_u95_um) AS k FROM region_summary").to_pylist()[0]["k"] == 0
    assert store.query("SELECT count(value_u95_um) AS k FROM wear_trends").to_pylist()[0]["k"] == 0
