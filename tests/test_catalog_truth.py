"""A catalog that tells the truth (issue 11, item 5) and one run per run_id (item 1, the service's
side): an ingest that died is marked interrupted by the next command, a refused re-ingest is a failed
attempt of a run that stays ingested, concurrent writers of the same run never raise, and a run_id
stored under another launcher is refused before processing unless moved on purpose."""
from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from storage.catalog import Catalog
from storage.lease import owner_alive, this_owner

from .test_catalog import catalog_url, pg_server  # noqa: F401  (fixtures: SQLite, and PostgreSQL when reachable)

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


ROOT = Path(__file__).resolve().parents[1]


def cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def rows(store, sql):
    return json.loads(cli("query", "--store", store, "--format", "json", sql).stdout)


def counts(store) -> dict:
    """Rows per run of every per-run dataset."""
    out = {}
    for name in ("runs", "poses", "deviation", "straightness", "region_summary"):
        for r in rows(store, f"SELECT run_id, count(*) AS n FROM {name} GROUP BY run_id"):
            out[(name, r["run_id"])] = r["n"]
    return out


def dead_owner() -> str:
    """The owner text of a process of this host that has ended."""
    code = "from storage.lease import this_owner; print(this_owner())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    return out.stdout.strip()


def _copy(run, dest, **meta):
    shutil.copytree(run, dest)
    doc = json.loads((dest / "run.json").read_text())
    doc.update(meta)
    (dest / "run.json").write_text(json.dumps(doc))
    return dest


# ---------------------------------------------------------------------------- interrupted attempts
def test_owner_alive():
    assert owner_alive(this_owner()) is True
    assert owner_alive(dead_owner()) is False
    host, pid, start = this_owner().split(":")
    assert owner_alive(f"{host}:{pid}:{int(start) + 1}") is False  # the pid, reused by another process
    assert owner_alive("another-host:1:1") is None and owner_alive(None) is None


def test_an_attempt_that_died_is_interrupted_on_next_open(catalog_url):  # noqa: F811
    cat = Catalog(catalog_url)
    cat.started("new", "/inbox/new", "h1", "cli", owner=dead_owner())
    cat.started("alive", "/inbox/alive", "h1", "cli")  # this process
    cat.started("remote-live", "/inbox/r1", "h1", "cli", owner="another-host:7:7")
    cat.started("remote-dead", "/inbox/r2", "h1", "cli", owner="another-host:8:8", lease_s=-1)
    cat.started("dagster", "/inbox/d", "h1", "dagster", owner=None, lease_s=-1)
    # a stored run re-ingested by a process that died: it stays ingested, its attempt interrupted
    cat.started("stored", "/inbox/s", "h1", "cli")
    cat.ingested("stored", launcher_id="L01", shot_count=300, n_frames=60, n_frames_skipped=0, rms_median_um=5.0,
                 store_path="/store/s", config_hash="h1")
    cat.started("stored", "/inbox/s", "h2", "cli", owner=dead_owner())
    assert cat.run("new")["status"] == "processing" and cat.run("stored")["last_attempt_status"] == "processing"
    cat2 = Catalog(catalog_url)  # the next command
    got = {r["run_id"]: r for r in cat2.runs()}
    assert {k: (r["status"], r["last_attempt_status"]) for k, r in got.items()} == {
        "new": ("interrupted", "interrupted"), "alive": ("processing", "processing"),
        "remote-live": ("processing", "processing"), "remote-dead": ("interrupted", "interrupted"),
        "dagster": ("interrupted", "interrupted"), "stored": ("ingested", "interrupted")}
    assert "is gone" in got["new"]["reason"] and "lease expired" in got["remote-dead"]["reason"]
    assert got["stored"]["reason"] is None and "is gone" in got["stored"]["last_attempt_reason"]
    assert got["stored"]["config_hash"] == "h1"  # the stored version's
    assert cat2.mark_interrupted() == []
    # a new attempt of an interrupted run starts afresh
    cat2.started("new", "/inbox/new", "h1", "cli")
    assert cat2.run("new")["status"] == "processing" and cat2.run("new")["reason"] is None


def _concurrent_attempt(url, run_id, barrier, errors):
    try:
        cat = Catalog(url)
        barrier.wait(timeout=60)
        cat.received(run_id, f"/inbox/{run_id}", "L09", 300, "campaign 9")
        cat.started(run_id, f"/inbox/{run_id}", "h1", "cli")
        cat.record_checks(run_id, [{"name": "coverage", "stage": "grid", "verdict": "pass", "blocking": True,
                                    "description": "coverage"}])
        cat.ingested(run_id, launcher_id="L09", shot_count=300, campaign="campaign 9", n_frames=60,
                     n_frames_skipped=0, rms_median_um=5.0, store_path=f"/store/{run_id}", config_hash="h1")
    except BaseException as exc:  # noqa: BLE001 - reported to the test
        errors.put(f"{type(exc).__name__}: {exc}")


@pytest.mark.parametrize("n", [2, 3])
def test_concurrent_writers_of_the_same_new_run_never_raise(catalog_url, n):  # noqa: F811
    """n processes record the same new run (and its new launcher and campaign) at the same moment."""
    Catalog(catalog_url).close()
    ctx = mp.get_context("fork")  # each process opens its own engine
    rounds = 3
    errors = ctx.Queue()
    for k in range(rounds):
        barrier = ctx.Barrier(n)
        procs = [ctx.Process(target=_concurrent_attempt, args=(catalog_url, f"L09-{k}", barrier, errors))
                 for _ in range(n)]
        for p in procs:
            p.start()
        for p in procs:
            p.join(120)
    found = []
    while not errors.empty():
        found.append(errors.get())
    assert found == []
    cat = Catalog(catalog_url)
    got = cat.runs(launcher_id="L09")
    assert [(r["run_id"], r["status"], r["attempts"]) for r in got] == [(f"L09-{k}", "ingested", n) for k in range(rounds)]
    assert [c["name"] for c in cat.campaigns("L09")] == ["campaign 9"]


# ---------------------------------------------------------------------------- refused attempts
def test_a_refused_reingest_leaves_the_stored_run_ingested(tmp_path, small_run):
    store = tmp_path / "store"
    assert cli("ingest", small_run, "--store", store).exit_code == 0
    before = counts(store)
    bad = tmp_path / "bad" / small_run.name
    shutil.copytree(small_run, bad)
    data = (bad / "points.parquet").read_bytes()
    (bad / "points.parquet").write_bytes(data[: len(data) // 2])
    r = cli("ingest", bad, "--store", store)
    assert r.exit_code == 1 and "truncated" in r.stderr and "Traceback" not in r.output
    row = Catalog(store_root=store).run("L01-000300-a")
    assert (row["status"], row["reason"], row["last_attempt_status"]) == ("ingested", None, "failed")
    assert "points.parquet" in row["last_attempt_reason"] and row["attempts"] == 2
    assert row["n_frames"] == 60 and row["store_path"]
    assert counts(store) == before
    out = json.loads(cli("runs", "--store", store, "--format", "json").stdout)
    assert [(x["status"], x["last_attempt_status"]) for x in out] == [("ingested", "failed")]
    assert "truncated" in out[0]["last_attempt_reason"]
    # a good attempt afterwards: ingested again, its attempt too
    assert cli("ingest", small_run, "--store", store).exit_code == 0
    row = Catalog(store_root=store).run("L01-000300-a")
    assert (row["status"], row["last_attempt_status"], row["last_attempt_reason"]) == ("ingested", "ingested", None)


def test_a_run_id_of_another_launcher_is_refused_unless_moved(tmp_path, small_run):
    store = tmp_path / "store"
    g01 = _copy(small_run, tmp_path / "g" / "G01-x", run_id="X-1", launcher_id="G01")
    f01 = _copy(small_run, tmp_path / "f" / "F01-x", run_id="X-1", launcher_id="F01")
    assert cli("ingest", g01, "--store", store).exit_code == 0
    before = counts(store)
    r = cli("ingest", f01, "--store", store)
    assert r.exit_code == 1, r.output
    [line] = [x for x in r.stderr.splitlines() if "FAILED" in x]
    assert f"{f01 / 'run.json'}: field 'launcher_id': run 'X-1' is already stored under launcher 'G01' and this " \
           f"run is of launcher 'F01': refused (to move it to 'F01' on purpose, ingest with --move)" in line
    assert rows(store, "SELECT launcher_id FROM runs") == [{"launcher_id": "G01"}] and counts(store) == before
    row = Catalog(store_root=store).run("X-1")
    assert (row["status"], row["launcher_id"], row["last_attempt_status"]) == ("ingested", "G01", "failed")
    assert rows(store, "SELECT DISTINCT launcher_id FROM wear_trends") == [{"launcher_id": "G01"}]
    # moved on purpose: stored under F01 only; both launchers refreshed
    r = cli("ingest", f01, "--store", store, "--move")
    assert r.exit_code == 0, r.output
    assert "launcher F01: 28 trends" in r.stdout and "launcher G01: 0 trends" in r.stdout
    assert rows(store, "SELECT launcher_id FROM runs") == [{"launcher_id": "F01"}]
    assert rows(store, "SELECT DISTINCT launcher_id FROM wear_trends") == [{"launcher_id": "F01"}]
    assert Catalog(store_root=store).run("X-1")["launcher_id"] == "F01"
    assert not any(s["stale"] for s in rows(store, "SELECT * FROM fleet_status"))
