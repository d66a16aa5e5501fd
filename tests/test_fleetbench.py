"""`bore bench fleet` at a tiny scale: the synthesised fleet has the real schemas and layout (so the
timed queries go through the store's real views), its summaries agree with its cells, the wear it
was built with comes back out of the ``wear_trends`` view, and the command prints its tables (the
queries, the storage, a new run's refresh against the runs stored)."""
from __future__ import annotations

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.bench.fleet import FleetSpec, synthesise
from pipelines.fleet import refresh_launcher
from storage.store import Store
from storage.tables import SCHEMAS

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


def test_synthetic_fleet_has_the_real_schemas_and_layout(tmp_path):
    spec = FleetSpec(launchers=2, inspections=4, frames=12)
    store = Store(tmp_path / "fleet")
    out = synthesise(store, spec)
    assert out["runs"] == 8 and out["cells"] == 8 * 12 * out["n_bins"]
    runs = sorted(store.root.glob("runs/launcher_id=*/shot_count=*/run_id=*/v=*"))  # one version each
    assert len(runs) == 8
    for r in runs:
        for name, schema in SCHEMAS.items():
            assert pq.read_schema(r / f"{name}.parquet").equals(schema, check_metadata=False), (r, name)
    n = store.query("SELECT count(*) AS n FROM deviation").column("n")[0].as_py()
    assert n == out["cells"]
    # region summaries are those of the cells
    chk = store.query("""SELECT s.mean_um, c.m, s.n_cells, c.k FROM region_summary s JOIN
        (SELECT run_id, region, avg(deviation_um) AS m, count(*) AS k FROM deviation GROUP BY ALL) c
        USING (run_id, region)""").to_pylist()
    assert len(chk) == 8 * 4
    assert all(abs(r["mean_um"] - r["m"]) < 1e-3 and r["n_cells"] == r["k"] for r in chk)
    # rails wear with shots (the model's rate is 0.01-0.05 um/shot at the breech); insulators gather
    # deposits (negative deviation, 1-4 nm/shot up to 2000 shots)
    for lid in ("L01", "L02"):
        refresh_launcher(store, lid)
    rates = store.query("SELECT region, rate_um_per_shot AS r FROM wear_trends WHERE metric = 'mean_um'").to_pylist()
    assert len([r for r in rates if "rail" in r["region"]]) == 4  # 2 launchers x 2 rails (it was vacuous before)
    assert all(r["r"] > 0.002 for r in rates if "rail" in r["region"])
    assert all(-0.0045 < r["r"] < -0.0005 for r in rates if "insulator" in r["region"])


def test_bench_fleet_command_prints_the_table(tmp_path):
    res = CliRunner().invoke(app, ["bench", "fleet", "--scale", "0.001", "--repeat", "1",
                                   "--store", str(tmp_path / "fleet"), "--refresh-runs", "2,3",
                                   "--refresh-launchers", "3", "--refresh-frames", "20", "--no-reference"])
    assert res.exit_code == 0, res.output
    for q in ("launcher_trend", "fleet_worst_locations", "run_map", "MiB_per_inspection"):
        assert q in res.output
    # the refresh after one new run, against 2 and 3 runs of one launcher and one of 3 launchers:
    # it read that run and its predecessor
    rows = [line.split() for line in res.stdout.splitlines() if line.strip()[:1].isdigit()]
    refresh = [r for r in rows if len(r) == 6]
    assert [r[:3] for r in refresh] == [["1", "2", "2"], ["1", "3", "3"], ["3", "3", "7"]]
    assert [r[4] for r in refresh] == ["2", "2", "2"]
    # a second call reuses the fleet rather than writing it again
    res2 = CliRunner().invoke(app, ["bench", "fleet", "--scale", "0.001", "--repeat", "1",
                                    "--store", str(tmp_path / "fleet"), "--refresh-runs", "", "--refresh-launchers", "0"])
    assert res2.exit_code == 0 and "synthesising" not in res2.output
