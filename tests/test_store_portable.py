"""``STORE/bore.duckdb`` opened as a user would, by the DuckDB versions pyproject.toml allows (the lowest
and the newest, each in a venv of its own, ``tests/tools.py``): after ``cp -a`` and ``mv`` it reads the
copy's files, never the original's, from any working directory; ATTACHed, it refuses in one line."""
from __future__ import annotations

import json
import shutil
import subprocess
import textwrap

import numpy as np
import pytest

from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.base import VIEW_SCHEMAS
from storage.store import Store
from tests.helpers import ingest_ok
from tests.tools import duckdb_python

pytestmark = pytest.mark.slow  # the first run makes two venvs (about a minute); then ~15 s

READ = textwrap.dedent("""
    import json, os, sys
    import duckdb
    os.chdir(sys.argv[1])
    out = {"version": duckdb.__version__}
    con = duckdb.connect(sys.argv[2], read_only=True)
    rows = lambda sql: [list(r) for r in con.execute(sql).fetchall()]
    out["runs"] = rows("SELECT run_id FROM runs ORDER BY run_id")
    out["cells"] = rows("SELECT count(*), sum(deviation_um) FROM deviation")
    out["views"] = {v: rows(f"SELECT count(*) FROM {v}")[0][0] for v in sys.argv[3].split(",")}
    con.close()
    try:
        mem = duckdb.connect()
        mem.execute(f"ATTACH '{sys.argv[2]}' AS b (READ_ONLY)")
        out["attached"] = [list(r) for r in mem.execute("SELECT count(*) FROM b.runs").fetchall()]
    except duckdb.Error as exc:
        out["attached"] = str(exc).splitlines()[0]
    print(json.dumps(out))
""")

VIEWS = sorted(VIEW_SCHEMAS) + ["fleet_status"]


def _open(python, cwd, db):
    r = subprocess.run([str(python), "-c", READ, str(cwd), str(db), ",".join(VIEWS)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout)


@pytest.fixture(scope="module")
def original(tmp_path_factory, launcher):
    """A store (folder name with a space and a glob character) with one run and its fleet datasets."""
    root = tmp_path_factory.mktemp("portable")
    scan = ScanConfig(n_frames=40, points_per_frame=600)
    for shots in (300, 400):
        save_run(simulate_run(launcher, shots, np.random.default_rng(shots), scan), root / "runs" / f"L01-{shots:06d}-a")
    store = Store(root / "store")
    ingest_ok(root / "runs" / "L01-000300-a", store)
    return root, store.root


@pytest.mark.parametrize("which", ["lowest", "newest"])
def test_a_copied_or_moved_store_reads_its_own_files(original, tmp_path, which):
    python = duckdb_python(which)
    runs, first = original
    orig = tmp_path / "the store [1]*"
    shutil.copytree(first, orig)
    store = Store(orig)
    want = {"runs": [list(r.values()) for r in store.query("SELECT run_id FROM runs ORDER BY run_id").to_pylist()],
            "cells": [list(store.query("SELECT count(*), sum(deviation_um) FROM deviation").to_pylist()[0].values())]}
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-a", str(store.root), str(copy)], check=True)
    # the original goes on: a second run, so reading the original's files would show
    ingest_ok(runs / "runs" / "L01-000400-a", store)
    assert len(store.query("SELECT run_id FROM runs").to_pylist()) == 2
    # the copy, from another folder, from the original's folder, from its own
    for cwd in (tmp_path, orig, copy):
        got = _open(python, cwd, copy / "bore.duckdb")
        assert got["runs"] == want["runs"], (which, cwd)
        assert got["cells"][0][0] == want["cells"][0][0]
        assert got["cells"][0][1] == pytest.approx(want["cells"][0][1])
        assert all(n >= 0 for n in got["views"].values())
        assert got["views"]["fleet_status"] >= 1 and got["views"]["wear_trends"] > 0
        assert "open the file itself" in got["attached"], got["attached"]
    # moved: the folder it was copied from is gone, and so is the copy's old name
    moved = tmp_path / "moved here"
    subprocess.run(["mv", str(copy), str(moved)], check=True)
    got = _open(python, tmp_path, moved / "bore.duckdb")
    assert got["runs"] == want["runs"] and got["cells"][0][0] == want["cells"][0][0]
    # the original (rewritten by the project's DuckDB, read by this one) has both runs
    assert len(_open(python, tmp_path, orig / "bore.duckdb")["runs"]) == 2
    # relative to the working directory, as the DuckDB command line takes it
    got = _open(python, moved.parent, "moved here/bore.duckdb")
    assert got["runs"] == want["runs"]
    print(which, got["version"])
