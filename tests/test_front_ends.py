"""Every front end is one service: the same runs ingested through ``bore ingest``, ``bore demo
--no-dagster`` and Dagster in-process (``bore demo``) give identical store contents, catalog rows,
alerts and check verdicts, including a worn run at 2,400 shots."""
from __future__ import annotations

import math

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.demo import run_demo
from pipelines.settings import Settings, open_catalog, open_store
from storage.tables import DATASETS

pytestmark = [pytest.mark.dagster, pytest.mark.slow]

SHOTS = (0, 600, 2400)
FRAMES = 120
# differ by construction between front ends: where and when, not what
VOLATILE = {"source_path", "ingested_at"}
CATALOG_SAME = ("run_id", "launcher_id", "shot_count", "status", "reason", "config_hash", "n_frames",
                "n_frames_skipped", "rms_median_um")


def _table(store, name: str) -> list[dict]:
    keep = [c for c in store.query(f"SELECT * FROM {name} LIMIT 0").column_names if c not in VOLATILE]
    order = ", ".join(f'"{c}"' for c in keep)
    rows = store.query(f"SELECT {order} FROM {name} ORDER BY {order}").to_pylist()
    return [{k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in r.items()} for r in rows]


def _catalog(store) -> tuple[list[dict], list[dict]]:
    cat = open_catalog(store, Settings())
    runs = [{**{k: r[k] for k in CATALOG_SAME},
             "checks": sorted((c["stage"], c["name"], c["verdict"]) for c in (r["checks"] or []))}
            for r in cat.runs()]
    alerts = sorted((a["launcher_id"], a["region"], a["metric"], a["kind"], a["level"], a["raised_run_id"],
                     a["cleared_at"] is None) for a in cat.alerts())
    cat.close()
    return sorted(runs, key=lambda r: r["run_id"]), alerts


@pytest.fixture(scope="module")
def three_stores(tmp_path_factory):
    base = tmp_path_factory.mktemp("front-ends")
    lines: list[str] = []
    run_demo(base / "demo-plain", frames=FRAMES, seed=3, dagster=False, shots=SHOTS, echo=lines.append)
    run_demo(base / "demo-dagster", frames=FRAMES, seed=3, dagster=True, shots=SHOTS, echo=lines.append)
    res = CliRunner().invoke(app, ["ingest", str(base / "demo-plain" / "runs"), "--store", str(base / "cli-store")])
    assert res.exit_code == 0, res.output
    return {"cli": open_store(base / "cli-store", Settings()),
            "demo": open_store(base / "demo-plain" / "store", Settings()),
            "dagster": open_store(base / "demo-dagster" / "store", Settings())}


def test_the_store_is_the_same_whichever_door(three_stores):
    cli = three_stores["cli"]
    assert cli.query("SELECT count(*) AS n FROM runs").column(0)[0].as_py() == len(SHOTS)
    for name in DATASETS + ("wear_trends", "alerts", "findings", "wear_rate_map", "events"):
        ref = _table(cli, name)
        for door in ("demo", "dagster"):
            assert _table(three_stores[door], name) == ref, f"{name}: {door} differs from bore ingest"


def test_catalog_rows_alerts_and_verdicts_are_the_same(three_stores):
    ref_runs, ref_alerts = _catalog(three_stores["cli"])
    assert [r["status"] for r in ref_runs] == ["ingested"] * len(SHOTS)
    assert all(len(r["checks"]) == 8 for r in ref_runs), ref_runs
    for door in ("demo", "dagster"):
        runs, alerts = _catalog(three_stores[door])
        assert runs == ref_runs, f"catalog of {door} differs from bore ingest"
        assert alerts == ref_alerts, f"alerts of {door} differ from bore ingest"


def test_a_worn_run_gets_one_verdict_and_is_not_refused_for_wear(three_stores):
    verdicts = {}
    for door, store in three_stores.items():
        runs, _ = _catalog(store)
        worn = next(r for r in runs if r["shot_count"] == 2400)
        assert worn["status"] == "ingested", (door, worn["reason"])
        verdicts[door] = worn["checks"]
    assert verdicts["cli"] == verdicts["demo"] == verdicts["dagster"]
    got = dict(((s, n), v) for s, n, v in verdicts["cli"])
    # registration quality by figures that wear does not move (issue 12): a worn run passes them
    for name in ("pose_consistency", "registration_consistent", "registration_noise"):
        assert got[("deviation_grid", name)] == "pass", name


def test_front_end_is_recorded(three_stores):
    for door, expected in (("cli", "cli"), ("demo", "demo"), ("dagster", "dagster")):
        cat = open_catalog(three_stores[door], Settings())
        assert {r["front_end"] for r in cat.runs()} == {expected}
        cat.close()

