"""The run catalog against SQLite (always) and PostgreSQL (when reachable, see tests/pg.py)."""
from __future__ import annotations

import argparse
import math
import uuid
from datetime import datetime, timezone

import pytest
from sqlalchemy import create_engine, inspect, text

from analytics.errors import BoreError, StoreError
from tests.helpers import ingest, ingest_ok
from storage.catalog import HEAD_REVISION, MIGRATIONS, Catalog, default_catalog_url
from storage.store import Store

from .pg import fresh_database, local_server


pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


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
    insp = inspect(eng)
    tables = set(insp.get_table_names())
    assert {"launchers", "campaigns", "inspection_runs", "alerts", "alembic_version"} <= tables
    assert "thresholds" not in tables
    assert "checks" in {c["name"] for c in insp.get_columns("inspection_runs")}
    with eng.connect() as c:
        assert c.exec_driver_sql("SELECT version_num FROM alembic_version").scalar() == HEAD_REVISION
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


def _alembic_config(**attributes):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes.update(attributes)
    return cfg


def test_migration_0003_drops_thresholds_and_their_alerts_adds_checks(catalog_url):
    """A catalog made at 0002, with a threshold and an alert it raised beside a mirrored one."""
    from alembic import command

    eng = create_engine(catalog_url)
    with eng.begin() as conn:
        command.upgrade(_alembic_config(connection=conn), "0002")
    t0 = datetime(2026, 12, 1, tzinfo=timezone.utc)
    with eng.begin() as conn:
        conn.execute(text("INSERT INTO thresholds (launcher_id, region, metric, level, direction, limit_value, "
                          "created_at) VALUES ('*', '*', 'p99_um', 'warning', 'above', 80.0, :t)"), {"t": t0})
        conn.execute(text("INSERT INTO launchers (launcher_id, first_seen_at) VALUES ('L01', :t)"), {"t": t0})
        conn.execute(text("INSERT INTO inspection_runs (run_id, launcher_id, source_path, status, received_at, "
                          "attempts) VALUES ('r300', 'L01', '/inbox/r300', 'ingested', :t, 1)"), {"t": t0})
        conn.execute(text("INSERT INTO alerts (launcher_id, region, metric, level, value, limit_value, message, "
                          "raised_at, source) VALUES ('L01', 'upper_rail', 'p99_um', 'warning', 90.0, 80.0, "
                          ":message, :t, :source)"),
                     [{"message": f"from {src}", "t": t0, "source": src} for src in ("thresholds", "limits")])
    eng.dispose()
    cat = Catalog(catalog_url)  # upgrades 0002 -> 0003
    eng = create_engine(catalog_url)
    insp = inspect(eng)
    assert "thresholds" not in insp.get_table_names()
    assert "checks" in {c["name"] for c in insp.get_columns("inspection_runs")}
    eng.dispose()
    assert [a["message"] for a in cat.alerts()] == ["from limits"]
    assert cat.run("r300")["checks"] == []  # an old run: no checks recorded
    assert not hasattr(cat, "set_threshold") and not hasattr(cat, "evaluate_alerts")
    cat.record_checks("r300", [{"name": "coverage", "stage": "grid", "verdict": "pass", "blocking": False,
                                "description": "coverage"}])
    assert cat.run("r300")["checks"][0]["name"] == "coverage"


def test_alembic_by_hand_takes_the_url_from_its_config(tmp_path, monkeypatch):
    from alembic import command

    url = f"sqlite:///{tmp_path / 'by-hand.sqlite'}"
    monkeypatch.setenv("BORE_CATALOG_URL", f"sqlite:///{tmp_path / 'not-this.sqlite'}")  # ignored
    cfg = _alembic_config()
    cfg.cmd_opts = argparse.Namespace(x=[f"url={url}"])
    command.upgrade(cfg, "head")
    assert not (tmp_path / "not-this.sqlite").exists()
    eng = create_engine(url)
    with eng.connect() as c:
        assert c.exec_driver_sql("SELECT version_num FROM alembic_version").scalar() == HEAD_REVISION
    eng.dispose()


CHECK = {"name": "coverage", "stage": "grid", "verdict": "pass", "blocking": True,
         "description": "median coverage of the deviation grid"}


def test_record_checks_merge_by_name_and_reset_on_started(catalog_url):
    cat = Catalog(catalog_url)
    cat.started("L01-000300-a", "/inbox/L01-000300-a", "abc123", "cli")
    assert cat.run("L01-000300-a")["checks"] == []
    rms = dict(CHECK, name="rms", stage="registration", verdict="warn", blocking=False, value_um=float("nan"),
               limits={"warn_um": 8.0, "fail_um": math.inf})
    merged = cat.record_checks("L01-000300-a", [CHECK, rms])
    assert [c["name"] for c in merged] == ["coverage", "rms"]
    # coverage re-evaluated: replaced in place; a new check appended
    cat.record_checks("L01-000300-a", [dict(CHECK, verdict="fail", value=0.41),
                                       dict(CHECK, name="straightness", stage="straightness")])
    row = cat.run("L01-000300-a")
    assert [(c["name"], c["verdict"]) for c in row["checks"]] == [("coverage", "fail"), ("rms", "warn"),
                                                                   ("straightness", "pass")]
    got = {c["name"]: c for c in row["checks"]}
    assert got["rms"]["value_um"] is None and got["rms"]["limits"] == {"warn_um": 8.0, "fail_um": None}
    assert got["coverage"]["value"] == 0.41 and got["coverage"]["blocking"] is True
    assert got["coverage"]["description"] == CHECK["description"]
    assert [r["checks"] for r in cat.runs()] == [row["checks"]]
    # a new attempt starts with no checks
    cat.started("L01-000300-a", "/inbox/L01-000300-a", "abc123", "cli")
    assert cat.run("L01-000300-a")["checks"] == [] and cat.run("L01-000300-a")["attempts"] == 2


def test_record_checks_refuses_what_it_cannot_store(tmp_path):
    cat = Catalog(store_root=tmp_path)
    cat.started("r1", "/inbox/r1", "abc123", "cli")
    with pytest.raises(StoreError, match=r"field 'checks\[1\].verdict': expected one of pass, warn, fail"):
        cat.record_checks("r1", [CHECK, dict(CHECK, name="x", verdict="ok")])
    with pytest.raises(StoreError, match=r"field 'checks\[0\].stage': missing"):
        cat.record_checks("r1", [{k: v for k, v in CHECK.items() if k != "stage"}])
    with pytest.raises(StoreError, match="not in the catalog"):
        cat.record_checks("nope", [CHECK])
    assert cat.run("r1")["checks"] == []  # nothing half-recorded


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
    acked = cat.acknowledge(a["alert_id"], by="planner", note="rail grinding booked at 1,700 shots")
    assert acked["acknowledged_note"] == "rail grinding booked at 1,700 shots" and acked["acknowledged_at"]
    assert cat.acknowledge(a["alert_id"] + 99, by="planner") is None  # no such alert
    rec = dict(rec, status="cleared", cleared_run_id="r2250")
    assert cat.sync_alerts([rec], ["L01"])["cleared"] == 1
    (a,) = cat.alerts()
    assert a["cleared_run_id"] == "r2250" and a["acknowledged_by"] == "planner"
    assert a["acknowledged_note"] == "rail grinding booked at 1,700 shots"  # kept through the sync
    assert cat.alerts(active_only=True) == []


def test_ingest_records_into_catalog_and_broken_run_is_failed(catalog_url, small_run, tmp_path):
    store = Store(tmp_path / "store")
    cat = Catalog(catalog_url)
    rep = ingest_ok(small_run, store, catalog=cat)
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
    assert not ingest(broken, store, catalog=cat).ok
    bad = cat.run("L01-000300-b")
    assert bad["status"] == "failed" and "frames.parquet" in bad["reason"]
    assert store.query("SELECT run_id FROM runs").column("run_id").to_pylist() == [rep.run_id]


def test_url_is_explicit_else_sqlite_in_the_store(tmp_path, monkeypatch):
    monkeypatch.setenv("BORE_CATALOG_URL", "sqlite:///" + str(tmp_path / "env.db"))  # not read by storage
    assert default_catalog_url(tmp_path) == f"sqlite:///{tmp_path / 'catalog.sqlite'}"
    assert Catalog(store_root=tmp_path).url == f"sqlite:///{tmp_path / 'catalog.sqlite'}"
    cat = Catalog("sqlite:///" + str(tmp_path / "elsewhere.db"), store_root=tmp_path)
    assert cat.url.endswith("elsewhere.db") and (tmp_path / "elsewhere.db").exists()
    assert not (tmp_path / "env.db").exists()
    with pytest.raises(StoreError, match="needs the catalog's database URL") as exc:
        Catalog(store_root="s3://bucket/fleet")
    assert "BORE_CATALOG_URL" in str(exc.value)
    with pytest.raises(StoreError, match="needs a database URL or a store folder"):
        Catalog()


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
