"""Read-only queries (issue 11, item 2) and any store path (item 6): ``query`` runs one SELECT-like
statement on a connection that cannot write files, attach databases, load extensions, change
settings or read files outside the store; everything else is refused in one line and the store is
byte-for-byte unchanged. Store roots with quotes, brackets, spaces, ``*`` and Unicode work end to end."""
import os
import shutil

import duckdb
import pytest
from typer.testing import CliRunner

from analytics.errors import StoreError
from pipelines.cli import app
from storage.store import Store
from tests.helpers import ingest_ok, store_tree


pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


@pytest.fixture()
def stored(tmp_path, small_run):
    store = Store(tmp_path / "s")
    ingest_ok(small_run, store)
    return store


def _refused(store, sql, outside):
    before = store_tree(store.root)
    with pytest.raises(StoreError, match="^query (refused|failed): ") as exc:
        store.query(sql)
    assert "\n" not in str(exc.value)
    assert store_tree(store.root) == before, sql
    assert not any(outside.iterdir()), sql
    return str(exc.value)


def test_writes_attaches_settings_extensions_and_outside_files_are_refused(stored, tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    secret = tmp_path / "secret.csv"
    secret.write_text("a,b\n1,2\n")
    [dev] = [f"{p}/deviation.parquet" for p in stored.run_paths("L01-000300-a")]
    rows = stored.query("SELECT count(*) FROM deviation").column(0)[0].as_py()
    attacks = {
        f"COPY (SELECT 'x' AS zzz) TO '{dev}' (FORMAT parquet)": "COPY",
        f"COPY (SELECT 1 AS a) TO '{stored.root}/new.parquet' (FORMAT parquet)": "COPY",
        f"COPY (SELECT 1 AS a) TO '{outside}/x.csv'": "COPY",
        f"EXPLAIN ANALYZE COPY (SELECT 1 AS a) TO '{stored.root}/explained.csv'": "EXPLAIN only",
        f"ATTACH '{stored.root}/bore.duckdb' AS b": "ATTACH",
        "ATTACH ':memory:' AS m": "ATTACH",
        "SELECT * FROM read_text('/etc/hostname')": "Permission",
        f"SELECT * FROM read_csv('{secret}')": "Permission",
        f"SELECT * FROM read_blob('{stored.root}/catalog.sqlite')": "Permission",
        f"SELECT * FROM glob('{stored.root}/*')": "Permission",
        "SET enable_external_access = true": "SET",
        "RESET lock_configuration": "SET",
        "PRAGMA threads = 1": "SET",
        "PRAGMA show_tables": "PRAGMA",
        "INSTALL httpfs": "LOAD",
        "LOAD httpfs": "LOAD",
        "CREATE TABLE t AS SELECT 1 AS a": "CREATE",
        "CREATE OR REPLACE VIEW runs AS SELECT 1 AS a": "CREATE",
        "DROP VIEW runs": "DROP",
        "SELECT 1; SELECT 2": "expected one statement",
        f"SELECT 1; COPY (SELECT 1) TO '{outside}/y.csv'": "expected one statement",
        "CALL pragma_version()": "CALL",
        f"EXPORT DATABASE '{outside}/db'": "EXPORT",
    }
    for sql, why in attacks.items():
        assert why in _refused(stored, sql, outside), sql
    # and after all that: the data is intact and the views still there
    assert stored.query("SELECT count(*) FROM deviation").column(0)[0].as_py() == rows
    # the sandbox itself holds even for a connection a caller asks for
    con = stored.connect()
    with pytest.raises(duckdb.Error, match="disabled by configuration"):
        con.execute("SELECT * FROM read_text('/etc/hostname')")
    with pytest.raises(duckdb.Error, match="locked"):
        con.execute("SET enable_external_access = true")
    con.close()


def test_select_like_statements_run(stored):
    for sql in ["SELECT count(*) FROM runs", "WITH r AS (SELECT * FROM runs) SELECT run_id FROM r",
                "VALUES (1), (2)", "TABLE runs", "FROM runs", "DESCRIBE runs", "SHOW TABLES", "SUMMARIZE runs",
                "EXPLAIN SELECT * FROM poses", "EXPLAIN ANALYZE SELECT count(*) FROM deviation",
                "SELECT 1;", "-- a comment\nSELECT 1"]:
        stored.query(sql)
    # bore.duckdb, for users opening DuckDB directly, still has every view
    con = duckdb.connect(str(stored.root / "bore.duckdb"), read_only=True)
    assert con.execute("SELECT count(*) FROM poses").fetchone()[0] == 60
    con.close()


def test_bore_query_refuses_in_one_line_and_exits_non_zero(stored):
    r = CliRunner().invoke(app, ["query", "--store", str(stored.root),
                                 f"COPY (SELECT 'x' AS zzz) TO '{stored.root}/x.parquet' (FORMAT parquet)"])
    assert r.exit_code != 0 and "refused" in r.stderr and "COPY" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (stored.root / "x.parquet").exists()


@pytest.mark.parametrize("name", ["a'b", "st[x]", "with space", "Ünï*"])
def test_any_store_path_works_end_to_end(tmp_path, small_run, name):
    root = tmp_path / name
    # a sibling that a glob over the root would also match ('st[x]' matches 'stx', 'Ünï*' matches 'Ünïabc')
    decoy = Store(tmp_path / name.replace("[x]", "x").replace("*", "abc").replace("'", "").replace(" ", "_"))
    store = Store(root)
    rep = ingest_ok(small_run, store)
    assert os.fspath(rep.store_path).startswith(os.fspath(root))
    if decoy.root != store.root:
        shutil.copytree(small_run, tmp_path / "decoy-run")
        ingest_ok(tmp_path / "decoy-run", decoy)
    for view in ("runs", "poses", "deviation", "straightness", "region_summary"):
        n = store.query(f"SELECT count(DISTINCT run_id) AS n FROM {view}").column("n")[0].as_py()
        assert n == 1, view
    assert store.query("SELECT count(DISTINCT launcher_id) FROM wear_trends").column(0)[0].as_py() == 1
    assert store.query("SELECT count(*) FROM poses").column(0)[0].as_py() == 60
    assert store.read_run_table(rep.run_id, "runs", ["run_id"]).column(0).to_pylist() == [rep.run_id]
    r = CliRunner().invoke(app, ["query", "--store", str(root), "--format", "csv",
                                 "SELECT count(*) AS n FROM deviation"])
    assert r.exit_code == 0 and int(r.stdout.splitlines()[1]) > 0, r.output
    con = duckdb.connect(str(root / "bore.duckdb"), read_only=True)
    assert con.execute("SELECT count(*) FROM runs").fetchone()[0] == 1
    con.close()
