"""The store on S3-compatible object storage, against a real S3 server on loopback: moto in server
mode (HTTP on 127.0.0.1, a free port), reached through pyarrow's S3 client exactly as a deployment
reaches MinIO (the endpoint passed in, AWS credentials from the environment, read by the AWS SDK).
Nothing is mocked in the client. Checks: an ingest through the S3 store gives the same tables as the folder store;
re-ingesting replaces (one version, old objects gone); a write that dies before its pointer is
invisible and vacuumed; deleting; the Dagster per-run assets with ``BORE_STORE=s3://...``."""
from __future__ import annotations

import socket

import numpy as np
import pyarrow.fs as pafs
import pytest

from analytics.errors import StoreError
from tests.helpers import ingest, ingest_ok, moto_server
from sensors.simulator import ScanConfig, save_run, simulate_run
from storage import open_store
from storage.base import BoreStore
from storage.objectstore import ObjectStore
from storage.store import Store

pytestmark = pytest.mark.s3

SMALL = ScanConfig(n_frames=60, points_per_frame=600)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3_server():
    with moto_server() as url:
        yield url


@pytest.fixture()
def s3_env(s3_server, monkeypatch):
    monkeypatch.delenv("BORE_S3_ENDPOINT", raising=False)  # storage reads no environment variable
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "bore-test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "bore-test-secret")
    monkeypatch.setenv("AWS_REGION", "us-east-1")
    return s3_server


def _url(name: str) -> str:
    return f"s3://bore-test-{name}/fleet"


def _open(s3_env: str, name: str) -> ObjectStore:
    return open_store(_url(name), s3_endpoint=s3_env)


def _run(tmp_path, launcher, shots, seed=0):
    sim = simulate_run(launcher, shots, np.random.default_rng([shots, seed]), SMALL)
    return save_run(sim, tmp_path / f"L01-{shots:06d}-a")


def _sorted(table, keys):
    return table.sort_by([(k, "ascending") for k in keys])


def test_ingest_through_s3_equals_the_folder_store(s3_env, tmp_path, launcher):
    path = _run(tmp_path, launcher, 300)
    s3 = _open(s3_env, "equal")
    assert isinstance(s3, ObjectStore) and isinstance(s3, BoreStore)
    local = Store(tmp_path / "store")
    rep = ingest_ok(path, s3)
    ingest_ok(path, local)
    assert str(rep.store_path).startswith("s3://bore-test-equal/fleet/runs/launcher_id=L01/shot_count=300/")
    for name, keys in [("deviation", ["frame", "bin"]), ("poses", ["frame"]), ("region_summary", ["region"])]:
        a = _sorted(s3.query(f"SELECT * EXCLUDE (run_id) FROM {name}"), keys)
        b = _sorted(local.query(f"SELECT * EXCLUDE (run_id) FROM {name}"), keys)
        assert a.num_rows == b.num_rows > 0
        assert a.equals(b), name
    # the contract views work over the S3 datasets too
    assert s3.query("SELECT count(*) AS n FROM wear_trends").column("n")[0].as_py() > 0
    # the objects are really on the server: a second client (fresh connection) sees them
    fs = pafs.S3FileSystem(endpoint_override=s3_env.removeprefix("http://"), scheme="http",
                           access_key="bore-test", secret_key="bore-test-secret", region="us-east-1")
    names = [i.base_name for i in fs.get_file_info(pafs.FileSelector("bore-test-equal/fleet", recursive=True))]
    assert "deviation.parquet" in names and "config.json" in names


def test_reingest_replaces_and_old_objects_go(s3_env, tmp_path, launcher):
    store = _open(s3_env, "replace")
    path = _run(tmp_path, launcher, 600)
    first = ingest_ok(path, store).store_path
    second = ingest_ok(path, store).store_path
    assert first != second
    assert store.query("SELECT count(*) AS n FROM runs").column("n")[0].as_py() == 1
    n = store.query("SELECT count(*) AS n FROM deviation").column("n")[0].as_py()
    assert n == store.query("SELECT count(*) AS n FROM deviation WHERE run_id = 'L01-000600-a'").column("n")[0].as_py()
    fs, base = store.fs, store.base
    # the replaced version stays for the grace period (readers that listed the pointers before the
    # switch), then a write of the run or vacuum removes it
    assert fs.get_file_info(first.removeprefix("s3://")).type == pafs.FileType.Directory
    store.grace_s = 0
    store.vacuum()
    assert fs.get_file_info(first.removeprefix("s3://")).type == pafs.FileType.NotFound
    assert fs.get_file_info(second.removeprefix("s3://")).type == pafs.FileType.Directory
    man, _ = store._manifest()
    assert list(man.runs) == ["L01-000600-a"] and man.retired == []
    assert not [i for i in fs.get_file_info(pafs.FileSelector(f"{base}/_current", allow_not_found=True))]


def test_write_that_dies_before_its_commit_is_invisible_and_leaves_nothing(s3_env, tmp_path, launcher, monkeypatch):
    store = _open(s3_env, "crash")
    path = _run(tmp_path, launcher, 900)
    ingest_ok(path, store)
    before = _sorted(store.query("SELECT * FROM deviation"), ["frame", "bin"])
    objects_before = {i.path for i in store.fs.get_file_info(pafs.FileSelector(store.base, recursive=True))}
    real_put = store.objects.put

    def dying_put(key, data, **kw):
        if key.endswith("_manifest.json"):
            raise StoreError("writing failed: connection reset (simulated)", file=key)
        return real_put(key, data, **kw)

    monkeypatch.setattr(store.objects, "put", dying_put)
    rep = ingest(_run(tmp_path / "b", launcher, 900, seed=1), store)
    assert not rep.ok and "connection reset (simulated)" in rep.reason
    monkeypatch.setattr(store.objects, "put", real_put)
    after = _sorted(_open(s3_env, "crash").query("SELECT * FROM deviation"), ["frame", "bin"])
    assert after.equals(before)  # readers still see the old version, whole
    # the new version's objects were removed: the store holds what it held
    objects_after = {i.path for i in store.fs.get_file_info(pafs.FileSelector(store.base, recursive=True))}
    assert {p for p in objects_after - objects_before if not p.endswith("/")} == set()


def test_leftover_of_a_crashed_write_is_vacuumed(s3_env, tmp_path, launcher):
    store = _open(s3_env, "vacuum")
    ingest_ok(_run(tmp_path, launcher, 300), store)
    orphan = f"{store.run_path('L01', 300, 'L01-000300-a')}/v={1:020d}-deadbeef0000"
    store._put(f"{orphan}/deviation.parquet", b"half a file")
    assert store.query("SELECT count(DISTINCT run_id) AS n FROM deviation").column("n")[0].as_py() == 1
    assert store.vacuum() == 1
    assert store.fs.get_file_info(orphan).type == pafs.FileType.NotFound
    assert store.query("SELECT count(*) AS n FROM runs").column("n")[0].as_py() == 1


def test_delete_run(s3_env, tmp_path, launcher):
    store = _open(s3_env, "delete")
    ingest_ok(_run(tmp_path, launcher, 300), store)
    assert store.delete_run("L01-000300-a") is True
    assert store.query("SELECT count(*) AS n FROM deviation").column("n")[0].as_py() == 0
    assert store.delete_run("L01-000300-a") is False


def test_query_binds_parameters_on_s3(s3_env, tmp_path, launcher):
    store = _open(s3_env, "params")
    ingest_ok(_run(tmp_path, launcher, 300), store)
    q = "SELECT count(*) AS n FROM region_summary WHERE launcher_id = ? AND shot_count = ?"
    assert store.query(q, ["L01", 300]).column("n")[0].as_py() > 0
    assert store.query(q, ["L01' OR '1'='1", 300]).column("n")[0].as_py() == 0
    assert store.read_run_bytes("L01-000300-a", "run.json").startswith(b"{")
    assert store.read_run_table("L01-000300-a", "runs", ["shot_count"]).column(0).to_pylist() == [300]


def test_unreachable_server_is_one_line_error(monkeypatch):
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "x")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "y")
    monkeypatch.setenv("AWS_EC2_METADATA_DISABLED", "true")
    with pytest.raises(StoreError, match="cannot reach the object store"):
        open_store("s3://nowhere/fleet", s3_endpoint=f"http://127.0.0.1:{_free_port()}")


def test_bad_endpoint_names_the_setting():
    with pytest.raises(StoreError, match="field 'BORE_S3_ENDPOINT': expected a URL like http://host:9000"):
        ObjectStore("s3://bucket/fleet", endpoint="http://")


@pytest.mark.dagster
def test_dagster_assets_store_on_s3(s3_env, tmp_path, launcher, monkeypatch):
    import dagster as dg

    monkeypatch.setenv("BORE_S3_ENDPOINT", s3_env)  # for pipelines/settings.py

    from pipelines.dagster import fleet_assets, resources, run_assets

    inbox = tmp_path / "inbox"
    path = _run(inbox, launcher, 300)
    bore = resources.BoreResource(store_dir=_url("dagster"), inbox_dir=str(inbox),
                          catalog_url=f"sqlite:///{tmp_path / 'catalog.sqlite'}")
    with dg.instance_for_test() as instance:
        instance.add_dynamic_partitions(run_assets.RUNS.name, [path.name])
        res = dg.materialize(run_assets.PER_RUN + fleet_assets.FLEET, partition_key=path.name, instance=instance,
                             resources={"bore": bore}, selection=run_assets.PER_RUN)
        assert res.success
    store = _open(s3_env, "dagster")
    assert store.query("SELECT count(*) AS n FROM runs").column("n")[0].as_py() == 1
    assert bore.catalog().run(path.name)["status"] == "ingested"


def test_ids_are_exact_and_a_run_id_is_one_run_on_s3(s3_env, tmp_path, launcher):
    """X-Ω and X-Ж (one folder each in the old, lossy encoding: X-_) are two runs; a run_id stored
    under another launcher is refused unless moved; a snapshot reads one state."""
    import pyarrow as pa

    from analytics.errors import StoreError
    from tests.test_store_concurrency import _tables

    def tables(run_id, launcher_id):
        out = {}
        for name, t in _tables(6, 0).items():
            for col, v in (("run_id", run_id), ("launcher_id", launcher_id)):
                t = t.set_column(t.schema.get_field_index(col), col, pa.array([v] * t.num_rows, pa.string()))
            out[name] = t
        return out

    store = _open(s3_env, "ids")
    for rid in ("X-Ω", "X-Ж"):
        store.write_run(rid, "L01", 200, tables(rid, "L01"), {})
    assert sorted(store.query("SELECT run_id FROM runs").column(0).to_pylist()) == sorted(["X-Ж", "X-Ω"])
    assert store.stored_launcher("X-Ω") == "L01" and store.stored_launcher("X-_") is None
    with pytest.raises(StoreError, match="'L01'.*'G01'"):
        store.write_run("X-Ω", "G01", 200, tables("X-Ω", "G01"), {})
    with pytest.raises(StoreError, match="table runs has launcher_id"):
        store.write_run("X-Ω", "L01", 200, tables("X-Ω", "G01"), {})
    with store.snapshot():
        store.write_run("X-Ω", "G01", 200, tables("X-Ω", "G01"), {}, allow_move=True)
        assert store.query("SELECT count(*) FROM runs").column(0).to_pylist() == [2]
        assert store.stored_launcher("X-Ω") == "G01"  # the latest state, not the snapshot's
    assert store.query("SELECT count(*) FROM runs").column(0).to_pylist() == [2]
    with pytest.raises(StoreError, match="refused"):
        store.query("SELECT * FROM read_text('/etc/hostname'); SELECT 1")


def test_a_commit_whose_answer_is_lost_is_not_undone(s3_env, tmp_path, launcher, monkeypatch):
    """The manifest PUT reaches S3 but its answer does not: the write checks whether its commit
    landed (it did: the run is stored, its objects kept). When S3 cannot even be asked, the outcome
    is unknown: one line says so, and the objects stay (vacuum removes them if unnamed)."""
    store = _open(s3_env, "lost-answer")
    real_put, real_get = store.objects.put, store.objects.get

    def put_then_fail(key, data, **kw):
        real_put(key, data, **kw)
        if key.endswith("_manifest.json"):
            raise StoreError("writing failed: read timeout (simulated)", file=key)

    monkeypatch.setattr(store.objects, "put", put_then_fail)
    rep = ingest_ok(_run(tmp_path, launcher, 300), store)
    monkeypatch.setattr(store.objects, "put", real_put)
    assert store.query("SELECT count(*) FROM runs").column(0).to_pylist() == [1]
    assert store.read_run_table(rep.run_id, "runs", ["shot_count"]).column(0).to_pylist() == [300]

    down = []

    def fail(key, data, **kw):  # the server goes away as the manifest is put
        down.append(key)
        raise StoreError("writing failed: connection refused (simulated)", file=key)

    def get_fails(key, **kw):
        if down:
            raise StoreError("reading failed: connection refused (simulated)", file=key)
        return real_get(key, **kw)

    monkeypatch.setattr(store.objects, "put", fail)
    monkeypatch.setattr(store.objects, "get", get_fails)
    with pytest.raises(StoreError, match="commit outcome unknown .*run the write again"):
        store.write_run(*__import__("tests.test_s3_concurrency", fromlist=["_run"])._run(1, 0))
    monkeypatch.setattr(store.objects, "get", real_get)
    left = [i for i in store.fs.get_file_info(pafs.FileSelector(f"{store.base}/runs/launcher_id=L02", recursive=True))
            if i.type == pafs.FileType.File]
    assert left  # kept: the commit may have landed
