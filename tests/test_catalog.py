"""The run catalog against SQLite (always) and PostgreSQL (when reachable, see tests/pg.py)."""
from __future__ import annotations

import uuid

import pytest
from sqlalchemy import create_engine, inspect

from analytics.errors import BoreError
from pipelines.ingest import ingest_run
from storage.catalog import Catalog, default_catalog_url
from storage.store import Store

from .pg import fresh_database, local_server


@pytest.fixture(scope="session")
def pg_server():
    with local_server() as (url, why):
        yield url, why


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def catalog_url(request, tmp_path, pg_server):
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'catalog.sqlite'}"
    url, why = pg_server
    if url is None:
        pytest.skip(f"PostgreSQL not reachable: {why}")
    return fresh_database(url, f"bore_test_{uuid.uuid4().hex[:10]}")


def test_head_revision_constant_is_alembics_head():
    from alembic.config import Config
    from alembic.script import ScriptDirectory

    from storage.catalog import HEAD_REVISION, MIGRATIONS

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    assert ScriptDirectory.from_config(cfg).get_current_head() == HEAD_REVISION


def test_migrations_applied_on_open_and_idempotent(catalog_url):
    Catalog(catalog_url).close()
    eng = create_engine(catalog_url)
    tables = set(inspect(eng).get_table_names())
    assert {"launchers", "campaigns", "inspection_runs", "alerts", "thresholds", "alembic_version"} <= tables
    with eng.connect() as c:
        assert c.exec_driver_sql("SELECT version_num FROM alembic_version").scalar() == "0002"
    eng.dispose()
    cat = Catalog(catalog_url)  # second open: already at head, nothing to do
    assert cat.runs() == []


def test_run_lifecycle_received_ingested_failed(catalog_url):
    cat = Catalog(catalog_url)
    assert cat.received("L01-000300-a", "/inbox/L01-000300-a", "L01", 300, "campaign 3") is True
    assert cat.received("L01-000300-a", "/inbox/L01-000300-a", "L01", 300, "campaign 3") is False
    cat.started("L01-000300-a", "/inbox/L01-000300-a", "abc123", "dagster")
    assert cat.run("L01-000300-a")["status"] == "processing"
    cat.ingested("L01-000300-a", launcher_id="L01", shot_count=300, campaign="campaign 3", n_frames=60,
                 n_frames_skipped=2, rms_median_um=5.4, store_path="/store/x", timings_s={"register_s": 1.5},
                 config_hash="abc123")
    row = cat.run("L01-000300-a")
    assert row["status"] == "ingested" and row["reason"] is None and row["attempts"] == 1
    assert row["n_frames_skipped"] == 2 and row["rms_median_um"] == pytest.approx(5.4)
    assert row["timings_s"] == {"register_s": 1.5} and row["config_hash"] == "abc123"
    assert row["duration_s"] >= 0 and row["finished_at"] >= row["started_at"] >= row["received_at"]
    cat.received("L01-000600-a", "/inbox/L01-000600-a", "L01", 600, "campaign 3")
    cat.started("L01-000600-a", "/inbox/L01-000600-a", "abc123", "cli")
    cat.failed("L01-000600-a", "frames.parquet: not a Parquet file")
    bad = cat.run("L01-000600-a")
    assert bad["status"] == "failed" and bad["reason"] == "frames.parquet: not a Parquet file"
    assert [r["run_id"] for r in cat.runs(status="failed")] == ["L01-000600-a"]
    assert [r["run_id"] for r in cat.runs(launcher_id="L01")] == ["L01-000300-a", "L01-000600-a"]
    assert [c["name"] for c in cat.campaigns("L01")] == ["campaign 3"]
    assert [x["launcher_id"] for x in cat.launchers()] == ["L01"]
    # a retry of a failed run: processing again, attempts counted
    cat.started("L01-000600-a", "/inbox/L01-000600-a", "abc123", "cli")
    assert cat.run("L01-000600-a")["attempts"] == 2 and cat.run("L01-000600-a")["reason"] is None


def test_alerts_raised_acknowledged_cleared(catalog_url):
    cat = Catalog(catalog_url)
    cat.set_threshold("p99_um", 80.0, level="warning", region="upper_rail")
    cat.set_threshold("min_um", -1000.0, direction="below", level="action")
    rows = [{"launcher_id": "L01", "run_id": "r600", "region": "upper_rail", "p99_um": 89.4, "min_um": -12.0},
            {"launcher_id": "L01", "run_id": "r600", "region": "left_insulator", "p99_um": 8.4, "min_um": -5010.0}]
    assert cat.evaluate_alerts(rows) == {"raised": 2, "cleared": 0, "active": 2}
    assert cat.evaluate_alerts(rows) == {"raised": 0, "cleared": 0, "active": 2}  # not raised twice
    al = {a["metric"]: a for a in cat.alerts()}
    assert al["p99_um"]["level"] == "warning" and al["p99_um"]["value"] == pytest.approx(89.4)
    assert al["min_um"]["level"] == "action" and "below" in al["min_um"]["message"]
    cat.acknowledge(al["min_um"]["alert_id"], by="planner")
    assert cat.alerts(active_only=True)[1]["acknowledged_by"] == "planner"
    rows[1]["min_um"] = -20.0  # the foreign body was removed
    assert cat.evaluate_alerts(rows) == {"raised": 0, "cleared": 1, "active": 1}
    assert [a["metric"] for a in cat.alerts(active_only=True)] == ["p99_um"]
    with pytest.raises(BoreError, match="above"):
        cat.set_threshold("p99_um", 1.0, direction="sideways")


def test_store_alerts_are_mirrored_raised_updated_cleared(catalog_url):
    """The limits file's alerts (pipelines.fleet) reach the catalog: one row per episode."""
    cat = Catalog(catalog_url)
    base = {"launcher_id": "L01", "region": "upper_rail", "metric": "p99_um", "kind": "level",
            "raised_run_id": "r750", "threshold": 105.0, "status": "open"}
    rec = dict(base, run_id="r750", level="watch", value=110.0, message="watch", shot_count=750)
    assert cat.sync_alerts([rec], ["L01"]) == {"raised": 1, "updated": 0, "cleared": 0, "active": 1}
    rec = dict(base, run_id="r1500", level="warning", value=240.0, threshold=230.0, message="warning", shot_count=1500)
    assert cat.sync_alerts([rec], ["L01"]) == {"raised": 0, "updated": 1, "cleared": 0, "active": 1}
    (a,) = cat.alerts(active_only=True)
    assert a["level"] == "warning" and a["limit_value"] == 230.0 and a["source"] == "limits"
    cat.acknowledge(a["alert_id"], by="planner")
    rec = dict(rec, status="cleared", cleared_run_id="r2250")
    assert cat.sync_alerts([rec], ["L01"])["cleared"] == 1
    (a,) = cat.alerts()
    assert a["cleared_run_id"] == "r2250" and a["acknowledged_by"] == "planner"
    assert cat.alerts(active_only=True) == []


def test_ingest_records_into_catalog_and_broken_run_is_failed(catalog_url, small_run, tmp_path):
    store = Store(tmp_path / "store")
    cat = Catalog(catalog_url)
    rep = ingest_run(small_run, store, catalog=cat)
    row = cat.run(rep.run_id)
    assert row["status"] == "ingested" and row["front_end"] == "cli" and row["n_frames"] == rep.n_frames
    assert row["store_path"] == str(rep.store_path)
    # break another copy of the run: its frames table is truncated
    import shutil

    broken = tmp_path / "L01-000300-b"
    shutil.copytree(small_run, broken)
    import json

    doc = json.loads((broken / "run.json").read_text())
    doc["run_id"] = "L01-000300-b"
    (broken / "run.json").write_text(json.dumps(doc))
    data = (broken / "frames.parquet").read_bytes()
    (broken / "frames.parquet").write_bytes(data[: len(data) // 2])
    with pytest.raises(BoreError):
        ingest_run(broken, store, catalog=cat)
    bad = cat.run("L01-000300-b")
    assert bad["status"] == "failed" and "frames.parquet" in bad["reason"]
    assert store.query("SELECT run_id FROM runs").column("run_id").to_pylist() == [rep.run_id]


def test_default_url_is_sqlite_in_store_unless_env(tmp_path, monkeypatch):
    monkeypatch.delenv("BORE_CATALOG_URL", raising=False)
    assert default_catalog_url(tmp_path) == f"sqlite:///{tmp_path / 'catalog.sqlite'}"
    monkeypatch.setenv("BORE_CATALOG_URL", "sqlite:///" + str(tmp_path / "elsewhere.db"))
    cat = Catalog(store_root=tmp_path)
    assert cat.url.endswith("elsewhere.db") and (tmp_path / "elsewhere.db").exists()


def test_unreachable_catalog_is_one_line_error(tmp_path):
    with pytest.raises(BoreError, match="cannot open the catalog"):
        Catalog("sqlite:///" + str(tmp_path / "no" / "such" / "dir" / "c.db"))


def test_bore_runs_lists_the_catalog(small_run, tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from pipelines.cli import app

    monkeypatch.delenv("BORE_CATALOG_URL", raising=False)
    r = CliRunner().invoke(app, ["ingest", str(small_run), "--store", str(tmp_path / "s")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, ["runs", "--store", str(tmp_path / "s"), "--format", "csv"])
    assert r.exit_code == 0, r.output
    lines = r.output.strip().splitlines()
    assert lines[0].startswith("run_id,launcher_id,shot_count,status,reason")
    assert lines[1].startswith("L01-000300-a,L01,300,ingested,,") and len(lines) == 2
    r = CliRunner().invoke(app, ["runs", "--store", str(tmp_path / "s"), "--status", "nope"])
    assert r.exit_code == 2 and "expected one of" in r.output
