"""Exact identities in the store (issue 11, item 1): ids that an older, lossy folder encoding merged
are distinct runs and launchers and round-trip exactly; a Unicode run_id stores and every view still
queries; a run_id re-used by another launcher is refused unless moved on purpose; a store written in
the old layout keeps its runs."""
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from analytics.errors import StoreError
from storage.store import Store
from storage.tables import DATASETS
from tests.helpers import ingest, ingest_ok, store_tree

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


VIEWS = ("runs", "poses", "deviation", "straightness", "region_summary", "wear_trends", "alerts", "findings",
         "wear_rate_map")


def _as(run_dir, dest, run_id, launcher_id, shot_count=None):
    """A copy of the run folder ``run_dir`` at ``dest`` with other ids in its run.json."""
    shutil.copytree(run_dir, dest)
    meta = json.loads((dest / "run.json").read_text())
    meta.update(run_id=run_id, launcher_id=launcher_id)
    if shot_count is not None:
        meta["shot_count"] = shot_count
    (dest / "run.json").write_text(json.dumps(meta, ensure_ascii=False))
    return dest


def test_ids_a_lossy_encoding_merged_are_three_runs_and_two_launchers(tmp_path, small_run):
    store = Store(tmp_path / "s")
    ids = ["X-Ω", "X-Ж", "X-_"]
    for i, rid in enumerate(ids):
        ingest_ok(_as(small_run, tmp_path / f"r{i}", rid, "X1"), store)
    for i, lid in enumerate(["Л1", "Ж1"]):
        ingest_ok(_as(small_run, tmp_path / f"l{i}", f"{lid}-run", lid), store)
    got = store.query("SELECT run_id, launcher_id, shot_count, n_frames FROM runs ORDER BY run_id").to_pylist()
    assert sorted(r["run_id"] for r in got) == sorted(ids + ["Л1-run", "Ж1-run"])
    assert {r["run_id"]: r["launcher_id"] for r in got}["X-Ω"] == "X1"
    assert store.query("SELECT DISTINCT launcher_id FROM runs ORDER BY 1").column(0).to_pylist() == \
        sorted(["X1", "Л1", "Ж1"])
    # every view carries the exact ids, per run
    per_run = store.query("SELECT run_id, count(*) AS n FROM poses GROUP BY 1").to_pylist()
    assert {r["run_id"] for r in per_run} == set(ids) | {"Л1-run", "Ж1-run"}
    assert len({r["n"] for r in per_run}) == 1
    for rid in ids:
        assert store.stored_launcher(rid) == "X1"
        assert store.read_run_table(rid, "runs", ["run_id"]).column(0).to_pylist() == [rid]
    assert store.stored_launcher("Л1-run") == "Л1" and store.stored_launcher("nope") is None
    # three folders, named reversibly
    from storage.ids import decode_id
    folders = sorted(p.name for p in (store.root / "runs" / "launcher_id=X1" / "shot_count=300").iterdir())
    assert sorted(decode_id(f.removeprefix("run_id=")) for f in folders) == sorted(ids)


def test_unicode_run_id_stores_and_every_view_queries(tmp_path, small_run):
    store = Store(tmp_path / "s")
    rep = ingest(_as(small_run, tmp_path / "u", "F01-ünï-😀", "F01"), store)
    assert rep.ok, rep.reason
    ingest_ok(_as(small_run, tmp_path / "plain", "F01-000400-a", "F01", 400), store)
    for view in VIEWS:
        store.query(f"SELECT * FROM {view}")  # none fails
    assert store.query("SELECT count(*) FROM poses WHERE run_id = ?", ["F01-ünï-😀"]).column(0)[0].as_py() == 60
    assert "F01-ünï-😀" in store.query("SELECT run_id FROM runs").column(0).to_pylist()
    assert store.query("SELECT count(*) FROM wear_trends WHERE launcher_id = 'F01'").column(0)[0].as_py() > 0


def test_run_id_of_another_launcher_is_refused_then_moved_on_purpose(tmp_path, small_run):
    store = Store(tmp_path / "s")
    ingest_ok(_as(small_run, tmp_path / "g", "R-1", "G01"), store)
    before = store_tree(store.root)
    rep = ingest(_as(small_run, tmp_path / "f", "R-1", "F01"), store)
    assert not rep.ok
    assert "'G01'" in rep.reason and "'F01'" in rep.reason and "\n" not in rep.reason
    assert store_tree(store.root) == before  # not a byte changed
    assert store.stored_launcher("R-1") == "G01"
    # the same write through the store, refused, then moved with allow_move
    tables = {name: store.read_run_table("R-1", name) for name in DATASETS}
    moved = {name: t.set_column(t.schema.get_field_index("launcher_id"), "launcher_id",
                                pa.array(["F01"] * t.num_rows, pa.string())) for name, t in tables.items()}
    with pytest.raises(StoreError, match="'G01'.*'F01'"):
        store.write_run("R-1", "F01", 300, moved, {})
    store.write_run("R-1", "F01", 300, moved, {}, allow_move=True)
    assert store.stored_launcher("R-1") == "F01"
    for view in DATASETS:
        got = store.query(f"SELECT DISTINCT launcher_id FROM {view} WHERE run_id = 'R-1'").column(0).to_pylist()
        assert got == ["F01"], view
    assert store.query("SELECT count(*) FROM runs").column(0)[0].as_py() == 1


def test_a_store_of_the_old_layout_keeps_its_runs(tmp_path, small_run):
    """A store written before the manifest (run files directly in run_id=<old encoding>/, fleet files
    fleet/<name>.parquet, and an interrupted replace in .trash/): readers see every run, ids from the
    data; the first writer commits them and keeps them."""
    new = Store(tmp_path / "new")
    ingest_ok(_as(small_run, tmp_path / "a", "X-Ω", "L01"), new)
    ingest_ok(_as(small_run, tmp_path / "b", "L01-000400-a", "L01", 400), new)
    old = tmp_path / "old"
    (old / "fleet").mkdir(parents=True)
    for rid, folder in [("X-Ω", "runs/launcher_id=L01/shot_count=300/run_id=X-_"),
                        ("L01-000400-a", "runs/launcher_id=L01/shot_count=400/run_id=L01-000400-a")]:
        shutil.copytree(new.run_paths(rid)[0], old / folder)
    crashed = old / ".trash" / "0123abcd"  # the old code moved L01-000400-a aside, then was killed
    crashed.mkdir(parents=True)
    shutil.move(old / "runs/launcher_id=L01/shot_count=400/run_id=L01-000400-a", crashed / "data")
    (crashed / "origin.json").write_text(json.dumps(
        {"run_id": "L01-000400-a", "path": "/elsewhere/store/runs/launcher_id=L01/shot_count=400/run_id=L01-000400-a"}))
    for name in ("wear_trends", "alerts"):
        pq.write_table(new.query(f"SELECT * FROM {name}"), old / "fleet" / f"{name}.parquet")
    want = new.query("SELECT run_id, launcher_id, shot_count, n_frames FROM runs ORDER BY run_id")
    trends = new.query("SELECT count(*) FROM wear_trends").column(0)[0].as_py()
    reader = Store(old)
    assert reader.query("SELECT run_id, launcher_id, shot_count, n_frames FROM runs ORDER BY run_id").equals(want)
    assert reader.query("SELECT count(*) FROM wear_trends").column(0)[0].as_py() == trends > 0
    assert not (old / "manifest.json").exists()  # a reader wrote nothing
    # the first writer: commits the old runs, then writes a third
    ingest_ok(_as(small_run, tmp_path / "c", "L01-000500-a", "L01", 500), Store(old))
    got = Store(old).query("SELECT run_id FROM runs ORDER BY run_id").column(0).to_pylist()
    assert got == sorted(["X-Ω", "L01-000400-a", "L01-000500-a"])
    assert (old / "runs/launcher_id=L01/shot_count=400/run_id=L01-000400-a/runs.parquet").exists()
    assert not (old / ".trash").exists()
    # re-ingesting an old-layout run replaces it (the old folder's files go after the grace period)
    store = Store(old, grace_s=0)
    ingest_ok(_as(small_run, tmp_path / "d", "X-Ω", "L01"), store)
    ingest_ok(_as(small_run, tmp_path / "e", "L01-000600-a", "L01", 600), store)
    assert not (old / "runs/launcher_id=L01/shot_count=300/run_id=X-_").exists()
    assert store.query("SELECT count(*) FROM runs WHERE run_id = 'X-Ω'").column(0)[0].as_py() == 1
    assert np.isfinite(store.query("SELECT avg(rms_um) FROM poses").column(0)[0].as_py())
