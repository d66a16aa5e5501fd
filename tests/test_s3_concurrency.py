"""The S3 store under concurrent writers (issue 24), on a loopback moto server (tests/helpers.py):

- two writers racing one commit: exactly one compare-and-swap wins, the loser replays its change on
  the new manifest and wins next; both runs are stored;
- the same-run rule under that race: two writers of one run_id under two launchers, one is stored,
  the other refused, its objects gone; two fleet writes computed from one version: one conflicts;
- the refresh lease: a second refresh of a launcher waits for the first, a lease left by a dead
  holder expires, and one held longer than a caller waits is a one-line refusal;
- (slow) 4 rounds (the soak: 10) of 2-3 concurrent ``bore ingest`` processes, of one launcher and of
  several, with a reader process querying every fleet view in a loop: no failure anywhere, and every
  fleet view equal to a sequential ingest of the same runs into a folder store (in the test's process).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from analytics.errors import StoreError
from pipelines import freshness
from pipelines.bench.fleet_synth import FleetSpec, _bins, synth_run
from pipelines.fleet import compute_launcher, load_limits
from storage import open_store
from storage.catalog import Catalog
from storage.fleet import FLEET_SCHEMAS
from storage.lease import LeaseTimeout
from storage.manifest import FleetConflict
from storage.store import Store
from tests.helpers import ingest, moto_server
from tests.test_incremental_refresh import bit_equal

pytestmark = pytest.mark.s3

ROOT = Path(__file__).resolve().parents[1]
SPEC = FleetSpec(launchers=3, inspections=4, frames=40)


@pytest.fixture(scope="module")
def s3_server():
    with moto_server() as url:
        yield url


@pytest.fixture()
def s3_env(s3_server, monkeypatch):
    monkeypatch.delenv("BORE_S3_ENDPOINT", raising=False)
    for k, v in (("AWS_ACCESS_KEY_ID", "bore-test"), ("AWS_SECRET_ACCESS_KEY", "bore-test-secret"),
                 ("AWS_REGION", "us-east-1"), ("AWS_EC2_METADATA_DISABLED", "true")):
        monkeypatch.setenv(k, v)
    return s3_server


def _stores(endpoint, name, n=2):
    return [open_store(f"s3://bore-race-{name}/store", s3_endpoint=endpoint) for _ in range(n)]


def _run(li, k, seed=0):
    return synth_run(SPEC, li, k, np.random.default_rng([li, k, seed]), _bins())


def _racing(store, barrier):
    """Make ``store``'s next manifest PUT wait at ``barrier``: both writers then hold the same base."""
    real = store.objects.put
    armed = [True]

    def put(key, data, **kw):
        if key.endswith("_manifest.json") and armed[0]:
            armed[0] = False
            barrier.wait(30)
        return real(key, data, **kw)
    store.objects.put = put


def _race(fns):
    out, barrier = [None] * len(fns), threading.Barrier(len(fns))

    def go(i):
        try:
            out[i] = ("ok", fns[i](barrier))
        except Exception as exc:  # noqa: BLE001 - the outcome is asserted
            out[i] = ("error", exc)
    threads = [threading.Thread(target=go, args=(i,)) for i in range(len(fns))]
    [t.start() for t in threads]
    [t.join(120) for t in threads]
    return out


def test_two_writers_racing_one_commit_one_wins_and_the_loser_retries(s3_env):
    a, b = _stores(s3_env, "commit")
    a.write_run(*_run(2, 0))  # a first manifest both start from

    def writer(store, run):
        def go(barrier):
            _racing(store, barrier)
            return store.write_run(*run)
        return go
    out = _race([writer(a, _run(0, 0)), writer(b, _run(1, 0))])
    assert [o[0] for o in out] == ["ok", "ok"], out
    # exactly one compare-and-swap lost, and its writer replayed its change on the winner's manifest
    assert a.commits["conflicts"] + b.commits["conflicts"] == 1
    assert sorted([a.commits["attempts"] - 1, b.commits["attempts"]]) == [1, 2]  # a's first write: 1 attempt
    reader = _stores(s3_env, "commit", 1)[0]
    assert sorted(reader.query("SELECT run_id FROM runs").column(0).to_pylist()) == \
        ["L01-000200-a", "L02-000200-a", "L03-000200-a"]


def test_the_same_run_rule_and_fleet_writes_are_checked_by_the_swap(s3_env):
    a, b = _stores(s3_env, "rule")
    rid, lid, shots, tables, files = _run(0, 1)
    moved = {n: t.set_column(t.schema.get_field_index("launcher_id"), "launcher_id",
                             pa.array(["G01"] * t.num_rows)) for n, t in tables.items()}

    def writer(store, launcher, tabs):
        def go(barrier):
            _racing(store, barrier)
            return store.write_run(rid, launcher, shots, tabs, files)
        return go
    out = _race([writer(a, lid, tables), writer(b, "G01", moved)])
    assert sorted(o[0] for o in out) == ["error", "ok"], out
    [err] = [o[1] for o in out if o[0] == "error"]
    assert isinstance(err, StoreError) and "a run_id is one run" in str(err) and "\n" not in str(err)
    winner = next(s for s, o in zip((a, b), out) if o[0] == "ok")
    assert a.stored_launcher(rid) == (lid if winner is a else "G01")
    # the refused writer's version left nothing behind
    folders = {i.path.rsplit("/", 1)[-1] for i in a.fs.get_file_info(
        __import__("pyarrow.fs", fromlist=["x"]).FileSelector(a.base + "/runs", recursive=True))
        if i.path.rsplit("/", 1)[-1].startswith("v=")}
    assert len(folders) == 1
    # two fleet writes computed from the same version of a launcher's results: one is a conflict
    base = a.write_fleet({"fleet_state": FLEET_SCHEMAS["fleet_state"].empty_table()}, "L01")

    def fleet(store):
        def go(barrier):
            _racing(store, barrier)
            return store.write_fleet({"wear_trends": FLEET_SCHEMAS["wear_trends"].empty_table()}, "L01", expect=base)
        return go
    out = _race([fleet(a), fleet(b)])
    assert sorted(o[0] for o in out) == ["error", "ok"]
    assert isinstance(next(o[1] for o in out if o[0] == "error"), FleetConflict)


def test_refresh_lease_waits_expires_and_times_out(s3_env):
    a, b = _stores(s3_env, "lease")
    for k in range(3):
        a.write_run(*_run(0, k))
    limits = load_limits(a.root)
    out = _race([lambda bar, s=s: (bar.wait(), freshness.refresh_one(s, "L01", limits))[1] for s in (a, b)])
    assert [o[0] for o in out] == ["ok", "ok"], out
    assert out[0][1]["n_runs"] == out[1][1]["n_runs"] == 3
    full, _ = compute_launcher(a, "L01", limits)
    for name in ("wear_trends", "alerts", "findings", "wear_rate_map"):
        assert not bit_equal(a.read_fleet("L01", name), full[name]), name
    key = a._key("_leases/launcher_id=L01.json")
    raw, etag = a.objects.get(key)
    assert json.loads(raw)["expires_at"] == 0.0  # released
    # a holder that died: its lease runs out, then the next refresh takes it
    a.objects.put(key, json.dumps({"launcher_id": "L01", "owner": "elsewhere:1:1", "expires_at": time.time() + 1.5})
                  .encode(), if_match=etag)
    t0 = time.perf_counter()
    assert freshness.refresh_one(b, "L01", limits)["n_runs"] == 3
    assert time.perf_counter() - t0 >= 1.0
    # one held longer than the caller waits: refused in one line, nothing written
    raw, etag = a.objects.get(key)
    a.objects.put(key, json.dumps({"launcher_id": "L01", "owner": "elsewhere:1:1", "expires_at": time.time() + 60})
                  .encode(), if_match=etag)
    before = a.fleet_entry("L01").version
    with pytest.raises(freshness.FleetRefreshError, match="held by elsewhere:1:1 until .*waited 1 s"):
        freshness.refresh_one(b, "L01", limits, wait_s=1.0)
    assert a.fleet_entry("L01").version == before
    with pytest.raises(LeaseTimeout):
        with a.refresh_lease("L01", 0.2):
            pass


def test_a_lease_taken_over_is_lost_and_guards_the_commit(s3_env):
    """A holder that stalled past its lease's expiry finds it taken at its next renewal: ``check``
    (before every refresh commit) then refuses."""
    from storage.lease import LeaseLost

    [store] = _stores(s3_env, "lost", 1)
    store.lease_ttl_s = 0.6  # renewed every 0.2 s
    key = store._key("_leases/launcher_id=L01.json")
    with store.refresh_lease("L01", 1.0) as lease:
        lease.check()
        raw, etag = store.objects.get(key)
        store.objects.put(key, json.dumps({"launcher_id": "L01", "owner": "thief:1:1", "expires_at": time.time() + 60})
                          .encode(), if_match=etag)
        time.sleep(0.6)
        with pytest.raises(LeaseLost, match="launcher L01: the refresh lease expired"):
            lease.check()
    assert json.loads(store.objects.get(key)[0])["owner"] == "thief:1:1"  # released without clobbering it


# ---------------------------------------------------------------------------------------------- slow
READER = textwrap.dedent("""
    import json, os, sys, time, traceback
    from storage import open_store
    from storage.fleet import FLEET_SCHEMAS
    store = open_store(sys.argv[1], s3_endpoint=sys.argv[2])
    stop, n, failed = sys.argv[3], 0, []
    while not os.path.exists(stop):
        for view in list(FLEET_SCHEMAS) + ["fleet_status", "runs"]:
            try:
                store.query(f"SELECT * FROM {view}")
                n += 1
            except Exception as exc:
                failed.append(f"{view}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    print(json.dumps({"queries": n, "failed": failed}))
""")


def _bore(*args, env):
    return subprocess.Popen([sys.executable, "-m", "pipelines.cli", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _view(store, name):
    t = store.query(f"SELECT * FROM {name}")
    if name == "fleet_state":  # when and by whom differ; what it covers must not
        t = t.select(["launcher_id", "state", "n_runs", "last_run_id", "current_epoch", "n_epochs", "limits_source"])
    return t.sort_by([(c, "ascending") for c in t.column_names if not pa.types.is_floating(t.schema.field(c).type)]
                     + [(c, "ascending") for c in t.column_names if pa.types.is_floating(t.schema.field(c).type)])


@pytest.mark.slow
def test_concurrent_ingests_on_s3_lose_nothing_and_equal_a_sequential_ingest(s3_env, tmp_path, profile):
    """Four rounds: 2 runs of one launcher at once, one of each of 2 launchers, 3 of one, one of each of 3."""
    _concurrent_ingests_on_s3(s3_env, tmp_path, profile, n_rounds=4)


@pytest.mark.soak
def test_ten_rounds_of_concurrent_ingests_on_s3(s3_env, tmp_path, profile):
    _concurrent_ingests_on_s3(s3_env, tmp_path, profile, n_rounds=10)


def _concurrent_ingests_on_s3(s3_env, tmp_path, profile, n_rounds: int):
    from sensors.simulator import LauncherModel, ScanConfig, save_run, simulate_run

    scan = ScanConfig(n_frames=60, points_per_frame=600)
    models = {lid: LauncherModel.build(lid, profile, seed=s, bore_length_mm=2000.0)
              for lid, s in (("L01", 11), ("L02", 12), ("L03", 13))}
    shots = dict.fromkeys(models, 0)
    rounds = []
    for r in range(n_rounds):
        if r % 2 == 0:  # 2-3 runs of ONE launcher at once
            lid = list(models)[(r // 2) % 3]
            lids = [lid] * (2 if r % 4 == 0 else 3)
        else:           # one run of each of 2-3 launchers at once
            lids = list(models)[: 2 if r % 4 == 1 else 3]
        runs = []
        for lid in lids:
            sim = simulate_run(models[lid], shots[lid], np.random.default_rng([r, shots[lid]]), scan)
            runs.append(save_run(sim, tmp_path / "runs" / f"{lid}-{shots[lid]:06d}-a"))
            shots[lid] += 300
        rounds.append(runs)
    # the example limits without the fleet-rate reference: that one compares a launcher with the
    # others' trends at the time of its refresh, so it depends on the order of refreshes by design
    text = Path(load_limits(tmp_path).source).read_text()
    limits = tmp_path / "limits.toml"
    limits.write_text("\n".join(line for line in text.splitlines() if not line.startswith("fleet ")))
    url = "s3://bore-ingest-race/store"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "BORE_S3_ENDPOINT": s3_env, "BORE_LIMITS": str(limits),
           "BORE_CATALOG_URL": f"sqlite:///{tmp_path / 'catalog.sqlite'}"}
    stop = tmp_path / "stop"
    reader = subprocess.Popen([sys.executable, "-c", READER, url, s3_env, str(stop)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    bad_exit, unexpected = [], []
    try:
        for r, runs in enumerate(rounds):
            procs = [_bore("ingest", run, "--store", url, env=env) for run in runs]
            for p, run in zip(procs, runs):
                out, err = p.communicate(timeout=900)
                if "unexpected" in out + err or "Traceback" in out + err:
                    unexpected.append((r, run.name, err.strip()[-500:]))
                if p.returncode != 0:
                    bad_exit.append((r, run.name, p.returncode, err.strip()[-500:]))
    finally:
        stop.write_text("")
        out, err = reader.communicate(timeout=300)
    read = json.loads(out.strip().splitlines()[-1]) if out.strip() else {"queries": 0, "failed": [err[-500:]]}
    print(f"\nreader: {read['queries']} queries, {len(read['failed'])} failed; ingests: {sum(map(len, rounds))}")
    assert bad_exit == [] and unexpected == []
    assert read["failed"] == [] and read["queries"] > 0 and "unexpected" not in err
    # the same runs, one ingest after another, into a folder store: in this process, as `bore ingest`
    # does it (tests/test_front_ends.py: the CLI and the service store the same), with the same limits
    folder = tmp_path / "sequential"
    local, seq_cat = Store(folder), Catalog(f"sqlite:///{tmp_path / 'seq-catalog.sqlite'}")
    seq_limits = load_limits(folder, limits)
    for runs in rounds:
        for run in runs:
            rep = ingest(run, local, catalog=seq_cat, limits=seq_limits)
            assert rep.ok, (run.name, rep.reason)
    seq_cat.close()
    s3 = open_store(url, s3_endpoint=s3_env)
    assert not any(s["stale"] for s in freshness.fleet_status(s3))
    assert s3.query("SELECT count(*) FROM runs").column(0)[0].as_py() == sum(map(len, rounds))
    for name in list(FLEET_SCHEMAS) + ["fleet_status"]:
        if name == "fleet_status":
            cols = "launcher_id, state, covered_n_runs, n_runs, covered_last_run_id, stale, runs_changed"
            a, b = (st.query(f"SELECT {cols} FROM fleet_status ORDER BY launcher_id") for st in (s3, local))
        else:
            a, b = _view(s3, name), _view(local, name)
        assert a.num_rows == b.num_rows and not bit_equal(a, b), (name, bit_equal(a, b))


def test_a_store_of_the_old_s3_layout_reads_and_two_first_writers_migrate_it(s3_env):
    """Per-run pointers ``_current/run_id=<id>/<version>.json`` and one ``fleet/<dataset>.parquet``
    per dataset holding every launcher, no manifest: read as they are; the first two writers, racing,
    create the manifest (one by ``If-None-Match: *``, the other replaying on it) and split the fleet."""
    import pyarrow.fs as pafs

    from storage.base import parquet_bytes
    from storage.ids import encode_id

    src = _stores(s3_env, "legacy-src", 1)[0]
    for li, k in ((0, 0), (0, 1), (1, 0)):
        src.write_run(*_run(li, k))
    limits = load_limits(src.root)
    for lid in ("L01", "L02"):
        freshness.refresh_one(src, lid, limits)
    before = {n: _view(src, n) for n in FLEET_SCHEMAS}
    old = _stores(s3_env, "legacy-old", 1)[0]
    for rid, e in src.state().runs.items():
        rel = e.location.removeprefix(src.base + "/")
        for info in src.fs.get_file_info(pafs.FileSelector(e.location)):
            src.fs.copy_file(info.path, f"{old.base}/{rel}/{info.base_name}")
        version = rel.rsplit("/v=", 1)[1]
        old._put(old._location(f"_current/run_id={encode_id(rid)}/{version}.json"), json.dumps(
            {"run_id": rid, "path": f"{old.base}/{rel}", "launcher_id": e.launcher_id,
             "shot_count": e.shot_count}).encode())
    for name in FLEET_SCHEMAS:
        old._put(old._location(f"fleet/{name}.parquet"), parquet_bytes(src.read_fleet_all(name)))
    a, b = _stores(s3_env, "legacy-old")
    assert a.objects.get(a._key("_manifest.json")) is None
    assert sorted(a.query("SELECT run_id FROM runs").column(0).to_pylist()) == sorted(src.state().runs)
    assert all(not bit_equal(_view(a, n), before[n]) for n in FLEET_SCHEMAS)

    def writer(store, run):
        def go(barrier):
            _racing(store, barrier)
            return store.write_run(*run)
        return go
    out = _race([writer(a, _run(0, 2)), writer(b, _run(1, 1))])
    assert [o[0] for o in out] == ["ok", "ok"], out
    assert a.commits["conflicts"] + b.commits["conflicts"] == 1
    man, _ = a._manifest()
    assert len(man.runs) == 5 and sorted(man.fleet) == ["L01", "L02"]
    reader = _stores(s3_env, "legacy-old", 1)[0]
    assert all(not bit_equal(_view(reader, n), before[n]) for n in FLEET_SCHEMAS)
    # the split files of the loser were not named by the manifest: deleted
    named = {p for e in man.fleet.values() for p in e["files"].values()}
    listed = {i.path.removeprefix(reader.base + "/") for i in reader.fs.get_file_info(
        pafs.FileSelector(f"{reader.base}/fleet", recursive=True)) if i.type == pafs.FileType.File}
    assert listed - named == {f"fleet/{n}.parquet" for n in FLEET_SCHEMAS}  # the old files: their grace period
