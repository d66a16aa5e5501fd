"""The store: contract views, re-ingest replaces, atomic writes, recovery, bound query parameters,
the store interface, query formats."""
import json
import os

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from analytics.errors import StoreError
from pipelines.cli import app
from tests.helpers import ingest, ingest_ok
from storage import open_store
from storage.base import BoreStore, sql_string
from storage.store import Store

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


CONTRACT = {
    "runs": ["run_id", "launcher_id", "shot_count", "started_at", "n_frames", "profile_name"],
    "poses": ["run_id", "frame", "z_mm", "roll_rad", "tx_mm", "ty_mm", "rms_um", "iterations"],
    "deviation": ["run_id", "launcher_id", "shot_count", "frame", "z_mm", "s_mm", "region", "deviation_um"],
    "straightness": ["run_id", "frame", "z_mm", "side_um", "arch_um"],
    "region_summary": ["run_id", "launcher_id", "shot_count", "region", "mean_um", "p01_um", "p99_um",
                       "min_um", "max_um"],
    "wear_trends": ["launcher_id", "region", "metric", "rate_um_per_shot", "n_runs"],
    "alerts": ["launcher_id", "run_id", "region", "metric", "level", "value", "threshold", "message"],
}


def counts(store):
    return {v: store.query(f"SELECT count(*) AS n FROM {v}").column("n")[0].as_py()
            for v in ("runs", "poses", "deviation", "straightness", "region_summary")}


@pytest.mark.parametrize("empty", [True, False])
def test_contract_views_exist_with_their_columns(tmp_path, small_run, empty):
    store = Store(tmp_path / "s")
    if not empty:
        ingest_ok(small_run, store)
    for view, cols in CONTRACT.items():
        got = store.query(f"SELECT * FROM {view} LIMIT 0").column_names
        assert set(cols) <= set(got), (view, set(cols) - set(got))


def test_reingest_replaces_and_never_duplicates(tmp_path, small_run):
    store = Store(tmp_path / "s")
    ingest_ok(small_run, store)
    first = counts(store)
    assert first["runs"] == 1 and first["poses"] == 60 and first["deviation"] > 60 * 100
    ingest_ok(small_run, store)
    assert counts(store) == first
    # the run's shot count corrected upstream: it moves partition, still once
    meta = json.loads((small_run / "run.json").read_text())
    meta["shot_count"] = 301
    (small_run / "run.json").write_text(json.dumps(meta))
    ingest_ok(small_run, store)
    assert counts(store) == first
    assert store.query("SELECT shot_count FROM runs").column(0).to_pylist() == [301]
    assert len(store.run_paths(meta["run_id"])) == 1


def test_partitioned_by_launcher_and_shot_count(tmp_path, small_run):
    store = Store(tmp_path / "s")
    rep = ingest_ok(small_run, store)
    rel = rep.store_path.relative_to(store.root)
    assert rel.parts[:3] == ("runs", "launcher_id=L01", "shot_count=300")
    cfg = json.loads((rep.store_path / "config.json").read_text())
    assert cfg["config"]["registration"]["overlap"] == 0.75
    assert cfg["config"]["deviation"]["bin_mm"] == 1.0
    assert cfg["config_hash"] and "numpy" in cfg["versions"]
    assert (store.root / "bore.duckdb").exists()


def test_failed_write_leaves_the_store_as_it_was(tmp_path, small_run, monkeypatch):
    store = Store(tmp_path / "s")
    ingest_ok(small_run, store)
    before = counts(store)
    files_before = sorted(p.name for p in store.run_paths("L01-000300-a")[0].iterdir())
    calls = {"n": 0}
    real = pq.write_table

    def failing(table, where, **kw):
        calls["n"] += 1
        if calls["n"] == 3:
            raise OSError(28, "No space left on device")
        return real(table, where, **kw)
    monkeypatch.setattr(pq, "write_table", failing)
    rep = ingest(small_run, store)
    assert not rep.ok and "No space left on device" in rep.reason  # one line, the catalog says failed
    monkeypatch.setattr(pq, "write_table", real)
    assert counts(store) == before
    assert sorted(p.name for p in store.run_paths("L01-000300-a")[0].iterdir()) == files_before
    assert not any((store.root / ".staging").iterdir())


def test_interrupted_write_is_undone_by_the_next_writer(tmp_path, small_run):
    store = Store(tmp_path / "s")
    rep = ingest_ok(small_run, store)
    before = counts(store)
    manifest = (store.root / "manifest.json").read_bytes()
    # a writer killed after recording its intent and writing part of a new version, before the commit
    half = rep.store_path.parent / "v=99999999999999999999-dead"
    half.mkdir()
    (half / "runs.parquet").write_bytes(b"PAR1 half")
    (store.root / ".staging" / "99999999999999999999-dead.intent").write_text(
        half.relative_to(store.root).as_posix() + "\n")
    (store.root / ".staging" / "half-written.duckdb").write_bytes(b"")
    reader = Store(store.root)  # opening to read repairs nothing and needs no lock
    assert reader.run_paths(rep.run_id) == [rep.store_path] and counts(reader) == before
    assert half.exists() and (store.root / "manifest.json").read_bytes() == manifest
    assert store.vacuum() == 2  # what the next writer does first
    assert not half.exists() and not any((store.root / ".staging").iterdir())
    assert counts(Store(store.root)) == before


def test_query_error_is_one_line(tmp_path):
    store = Store(tmp_path / "s")
    with pytest.raises(StoreError, match="query failed: .*no_such_view") as exc:
        store.query("SELECT * FROM no_such_view")
    assert "\n" not in str(exc.value)


def _with_launcher(small_run, launcher_id):
    meta = json.loads((small_run / "run.json").read_text())
    meta["launcher_id"] = launcher_id
    (small_run / "run.json").write_text(json.dumps(meta))
    return small_run


def test_query_binds_parameters_a_quote_round_trips(tmp_path, small_run):
    # a quote in the store's own path too: the views' DDL builds that literal through sql_string
    store = Store(tmp_path / "O'Brien's store")
    rep = ingest_ok(_with_launcher(small_run, "O'Brien"), store)
    assert rep.store_path.relative_to(store.root).parts[1] == "launcher_id=O%27Brien"
    got = store.query("SELECT launcher_id, count(*) AS n FROM runs WHERE launcher_id = ? GROUP BY 1",
                      ["O'Brien"]).to_pylist()
    assert got == [{"launcher_id": "O'Brien", "n": 1}]
    by_name = store.query("SELECT run_id FROM region_summary WHERE launcher_id = $lid AND shot_count = $shots "
                          "LIMIT 1", {"lid": "O'Brien", "shots": 300})
    assert by_name.column("run_id").to_pylist() == [rep.run_id]
    # a value is data, not SQL: this matches nothing instead of everything
    assert store.query("SELECT count(*) AS n FROM runs WHERE launcher_id = ?",
                       ["x' OR '1'='1"]).column("n")[0].as_py() == 0
    assert store.query("SELECT ? AS v", ("it's",)).column("v").to_pylist() == ["it's"]
    assert sql_string("it's") == "'it''s'"


def test_both_stores_implement_the_interface(tmp_path):
    from storage.objectstore import ObjectStore

    store = open_store(tmp_path / "s")
    assert isinstance(store, Store) and isinstance(store, BoreStore) and issubclass(ObjectStore, BoreStore)
    for cls in (Store, ObjectStore):
        assert not cls.__abstractmethods__
    # what differs between the backends; writing runs and fleet results is shared (storage/base.py)
    assert {"_location", "_exists", "_open", "_state", "_transaction", "_stage", "refresh_lease", "vacuum",
            "_view_sources", "_filesystem"} == set(BoreStore.__abstractmethods__)

    class Half(BoreStore):  # forgot everything but where keys are
        def _location(self, key):
            return key

    with pytest.raises(TypeError, match="abstract method"):
        Half()


def test_write_run_requires_every_table(tmp_path):
    store = Store(tmp_path / "s")
    with pytest.raises(StoreError, match=r"tables missing for run r1: \['bore_size', 'deviation'"):
        store.write_run("r1", "L01", 300, {"runs": None}, {})
    assert store.run_paths("r1") == []


def test_vacuum_removes_leftovers_of_interrupted_writes(tmp_path, small_run):
    store = Store(tmp_path / "s")
    ingest_ok(small_run, store)
    (store.root / ".staging" / "half-written").mkdir()
    (store.root / ".staging" / "tmpx.duckdb").write_bytes(b"")
    assert store.vacuum() == 2
    assert not any((store.root / ".staging").iterdir())
    assert store.query("SELECT count(*) AS n FROM runs").column("n")[0].as_py() == 1


def test_query_formats_and_errors(tmp_path, small_run):
    store = tmp_path / "s"
    ingest_ok(small_run, Store(store))
    run = CliRunner().invoke
    r = run(app, ["query", "--store", str(store), "--format", "csv",
                  "SELECT region, n_cells FROM region_summary ORDER BY region"])
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "region,n_cells" and len(lines) == 5
    r = run(app, ["query", "--store", str(store), "--format", "json", "SELECT * FROM runs"])
    assert json.loads(r.stdout)[0]["run_id"] == "L01-000300-a"
    r = run(app, ["query", "--store", str(store), "SELECT * FROM runs"])
    assert "L01-000300-a" in r.stdout
    r = run(app, ["query", "--store", str(store), "SELECT * FROM no_such_view"])
    assert r.exit_code == 2 and "no_such_view" in r.stderr and "Traceback" not in r.stderr


def test_store_env_default(tmp_path, small_run, monkeypatch):
    monkeypatch.setenv("BORE_STORE", str(tmp_path / "env-store"))
    r = CliRunner().invoke(app, ["ingest", str(small_run)])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "env-store" / "runs").is_dir()


def test_store_on_a_file_is_refused(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(StoreError, match="not a folder"):
        Store(f)
