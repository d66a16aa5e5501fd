"""The Dagster front-end: definitions load, every per-run asset materialised in-process on a temporary
instance for a simulated run (and equal to what ``bore ingest`` stores), blocking checks, retries,
re-materialisation, the inbox sensor by its cursor, the sweep and the config-change sensor."""
from __future__ import annotations

import json
import shutil
from collections import Counter
from datetime import datetime, timezone

import dagster as dg
import numpy as np
import pyarrow.parquet as pq
import pytest

from pipelines import definitions as d
from pipelines.ingest import ingest_run
from sensors.simulator import ScanConfig, run_id_for, save_run, simulate_run
from storage.catalog import Catalog
from storage.store import Store

pytestmark = pytest.mark.dagster

SMALL = ScanConfig(n_frames=60, points_per_frame=600)


def write_run(launcher, inbox, shots, repeat=0, done=True):
    sim = simulate_run(launcher, shots, np.random.default_rng([shots, repeat]), SMALL, repeat=repeat)
    path = save_run(sim, inbox / run_id_for("L01", shots, repeat))
    if not done:
        (path / "DONE").unlink()
    return path


@pytest.fixture()
def env(tmp_path, monkeypatch):
    monkeypatch.delenv("BORE_CATALOG_URL", raising=False)
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    bore = d.BoreResource(store_dir=str(tmp_path / "store"), inbox_dir=str(inbox))
    with dg.instance_for_test() as instance:  # a temporary on-disk instance
        yield bore, inbox, instance


def materialize_run(bore, instance, run_id, **kw):
    instance.add_dynamic_partitions(d.RUNS.name, [run_id])
    return dg.materialize(d.PER_RUN, partition_key=run_id, instance=instance, resources={"bore": bore},
                          raise_on_error=False, **kw)


def meta(result, key):
    [ev] = [e for e in result.get_asset_materialization_events() if e.asset_key == dg.AssetKey(key)]
    return {k: v.value for k, v in ev.materialization.metadata.items()}


def steps(result, kind):
    return Counter(e.step_key for e in result.all_events if e.event_type_value == kind)


def test_definitions_load():
    dg.Definitions.validate_loadable(d.defs)
    repo = d.defs.get_repository_def()
    keys = {k.to_user_string() for k in repo.asset_graph.get_all_asset_keys()}
    assert keys == {"validated_run", "registered_poses", "deviation_grid", "straightness", "region_summary",
                    "stored_run", "wear_trends", "maintenance_alerts"}
    for job in ("ingest_run_job", "reprocess_launcher_job", "fleet_job"):
        assert d.defs.resolve_job_def(job) is not None
    assert {s.name for s in repo.sensor_defs} == {"inbox_sensor", "fleet_sensor", "config_change_sensor"}
    assert [s.name for s in repo.schedule_defs] == ["after_campaign_sweep"]
    checks = {k.name for k in repo.asset_graph.asset_check_keys}
    assert checks == {"z_strictly_increasing", "frames_skipped", "registration_rms", "registration_converged",
                      "contour_coverage", "spot_visibility"}


def test_every_asset_materialises_and_equals_bore_ingest(env, launcher, tmp_path):
    bore, inbox, instance = env
    path = write_run(launcher, inbox, 300)
    res = materialize_run(bore, instance, path.name)
    assert res.success
    assert {e.asset_key.to_user_string() for e in res.get_asset_materialization_events()} == {
        "validated_run", "registered_poses", "deviation_grid", "straightness", "region_summary", "stored_run"}
    checks = {c.check_name: c.passed for c in res.get_asset_check_evaluations()}
    assert len(checks) == 6 and all(checks.values()), checks
    v = meta(res, "validated_run")
    assert v["frames"] == 60 and v["frames_skipped"] == 0 and v["points"] > 30000
    r = meta(res, "registered_poses")
    assert 5.0 < r["rms_median_um"] < 15.0 and r["converged_fraction"] == 1.0  # 10 um noise
    s = meta(res, "stored_run")
    assert s["frames"] == 60 and s["frames_skipped"] == 0
    assert s["worst_deviation_um"] == pytest.approx(meta(res, "deviation_grid")["worst_deviation_um"])
    row = bore.catalog().run(path.name)
    assert row["status"] == "ingested" and row["front_end"] == "dagster" and row["n_frames"] == 60
    # one code path, two front-ends: `bore ingest` of the same run stores the same numbers
    other = Store(tmp_path / "cli-store")
    ingest_run(path, other)
    for table in ("poses", "deviation", "straightness", "region_summary"):
        a = pq.read_table(Store(bore.store_dir).run_paths(path.name)[0] / f"{table}.parquet")
        b = pq.read_table(other.run_paths(path.name)[0] / f"{table}.parquet")
        assert a.equals(b), table
    # the fleet sensor, by its cursor: one refresh per new stored run
    with dg.build_sensor_context(instance=instance) as ctx:
        f1 = d.fleet_sensor(ctx)
    assert [r.run_key for r in f1.run_requests] == [f"fleet:{f1.cursor}"]
    with dg.build_sensor_context(instance=instance, cursor=f1.cursor) as ctx:
        assert not d.fleet_sensor(ctx).run_requests
    # the fleet assets over the stored run; a threshold raises a maintenance alert
    bore.catalog().set_threshold("max_um", 1.0, level="warning")
    fleet = dg.materialize(d.PER_RUN + d.FLEET, selection=d.FLEET, instance=instance, resources={"bore": bore})
    assert fleet.success
    assert meta(fleet, "wear_trends")["runs_in_store"] == 1
    assert meta(fleet, "maintenance_alerts")["thresholds_raised"] == 4  # every region's max is above 1 um
    active = bore.catalog().alerts(active_only=True)
    assert sum(a["source"] == "thresholds" for a in active) == 4
    # the store's alerts (limits file) are mirrored into the catalog, one per open episode
    open_in_store = Store(bore.store_dir).query("SELECT count(*) AS n FROM alerts WHERE status = 'open'").column(0)[0].as_py()
    assert sum(a["source"] == "limits" for a in active) == open_in_store == meta(fleet, "maintenance_alerts")["limits_active"]


def test_rematerialising_replaces_never_duplicates(env, launcher):
    bore, inbox, instance = env
    path = write_run(launcher, inbox, 0)
    assert materialize_run(bore, instance, path.name).success
    assert materialize_run(bore, instance, path.name).success
    store = Store(bore.store_dir)
    assert len(store.run_paths(path.name)) == 1
    assert store.query("SELECT count(*) AS n FROM runs").column("n").to_pylist() == [1]
    assert store.query("SELECT count(*) AS n FROM poses").column("n").to_pylist() == [60]
    row = bore.catalog().run(path.name)
    assert row["status"] == "ingested" and row["attempts"] == 2
    assert len(bore.catalog().runs()) == 1


def test_broken_run_fails_in_catalog_and_store_untouched(env, launcher):
    bore, inbox, instance = env
    path = write_run(launcher, inbox, 300)
    data = (path / "points.parquet").read_bytes()
    (path / "points.parquet").write_bytes(data[: len(data) // 3])
    res = materialize_run(bore, instance, path.name)
    assert not res.success
    assert steps(res, "STEP_UP_FOR_RETRY") == Counter()  # bad input is not retried
    assert not res.get_asset_materialization_events()
    row = bore.catalog().run(path.name)
    assert row["status"] == "failed" and "points.parquet" in row["reason"]
    assert Store(bore.store_dir).query("SELECT count(*) AS n FROM runs").column("n").to_pylist() == [0]


def test_failed_blocking_check_stops_downstream(env, launcher):
    bore, inbox, instance = env
    path = write_run(launcher, inbox, 300)
    frames = pq.read_table(path / "frames.parquet")
    rng = frames.column("range_mm").to_numpy().copy()
    rng[[10, 11]] = rng[[11, 10]]  # the trolley "went back": z not strictly increasing
    cols = {n: frames.column(n) for n in frames.column_names}
    cols["range_mm"] = rng
    import pyarrow as pa

    pq.write_table(pa.table(cols), path / "frames.parquet")
    res = materialize_run(bore, instance, path.name)
    assert not res.success
    checks = {c.check_name: c.passed for c in res.get_asset_check_evaluations()}
    assert checks["z_strictly_increasing"] is False
    assert {e.asset_key.to_user_string() for e in res.get_asset_materialization_events()} == {"validated_run"}
    assert "registered_poses" not in steps(res, "STEP_START") and "stored_run" not in steps(res, "STEP_START")
    row = bore.catalog().run(path.name)
    assert row["status"] == "failed" and "z_strictly_increasing" in row["reason"]
    assert Store(bore.store_dir).run_paths(path.name) == []


def test_transient_failure_is_retried(env, launcher, monkeypatch):
    bore, inbox, instance = env
    path = write_run(launcher, inbox, 0)
    import pipelines.processing as proc

    real, calls = proc.register_run, []

    def flaky(run, cfg):
        calls.append(1)
        if len(calls) == 1:
            raise OSError("NFS hiccup")
        return real(run, cfg)

    monkeypatch.setattr(proc, "register_run", flaky)
    res = materialize_run(bore, instance, path.name)
    assert res.success and len(calls) == 2
    assert steps(res, "STEP_UP_FOR_RETRY") == Counter({"registered_poses": 1})
    assert bore.catalog().run(path.name)["status"] == "ingested"


# ---------------------------------------------------------------------------- the inbox sensor
def tick(bore, instance, cursor):
    with dg.build_sensor_context(instance=instance, cursor=cursor, resources={"bore": bore}) as ctx:
        return d.inbox_sensor(ctx)


def requested(result):
    return [(r.run_key, r.partition_key) for r in (result.run_requests or [])]


def test_inbox_sensor_cursor(env, launcher):
    bore, inbox, instance = env
    first = tick(bore, instance, None)
    assert requested(first) == [] and first.skip_reason
    # a new run
    a = write_run(launcher, inbox, 0)
    r1 = tick(bore, instance, first.cursor)
    assert requested(r1) == [("ingest:L01-000000-a", "L01-000000-a")]
    [add] = r1.dynamic_partitions_requests
    assert add.partitions_def_name == "bore_runs" and list(add.partition_keys) == ["L01-000000-a"]
    assert bore.catalog().run("L01-000000-a")["status"] == "received"
    # the same run again: nothing
    r2 = tick(bore, instance, r1.cursor)
    assert requested(r2) == [] and r2.cursor == r1.cursor
    # an incomplete run (no DONE yet) is not requested; once DONE lands it is, once
    b = write_run(launcher, inbox, 300, done=False)
    r3 = tick(bore, instance, r2.cursor)
    assert requested(r3) == [] and bore.catalog().run(b.name) is None
    (b / "DONE").write_bytes(b"")
    r4 = tick(bore, instance, r3.cursor)
    assert requested(r4) == [("ingest:L01-000300-a", "L01-000300-a")]
    # two runs at once: both, each with its own run key
    write_run(launcher, inbox, 600)
    write_run(launcher, inbox, 600, repeat=1)
    r5 = tick(bore, instance, r4.cursor)
    assert requested(r5) == [("ingest:L01-000600-a", "L01-000600-a"), ("ingest:L01-000600-b", "L01-000600-b")]
    assert sorted(json.loads(r5.cursor)["seen"]) == [a.name, b.name, "L01-000600-a", "L01-000600-b"]
    assert requested(tick(bore, instance, r5.cursor)) == []
    # a run whose folder name is not its run id is keyed by run.json's run_id
    shutil.copytree(a, inbox / "trolley-dump-17")
    doc = json.loads((inbox / "trolley-dump-17" / "run.json").read_text())
    doc["run_id"] = "L01-000000-z"
    (inbox / "trolley-dump-17" / "run.json").write_text(json.dumps(doc))
    r6 = tick(bore, instance, r5.cursor)
    assert requested(r6) == [("ingest:L01-000000-z", "L01-000000-z")]
    assert bore.run_path("L01-000000-z") == (inbox / "trolley-dump-17").absolute()


def test_inbox_sensor_skips_runs_already_ingested(env, launcher):
    bore, inbox, instance = env
    a = write_run(launcher, inbox, 0)
    ingest_run(a, Store(bore.store_dir), catalog=bore.catalog())
    r = tick(bore, instance, None)  # a fresh cursor over a run `bore ingest` already took
    assert requested(r) == [] and json.loads(r.cursor)["seen"] == [a.name]
    import os
    import time

    later = time.time() + 5  # the trolley re-delivers the run (a new DONE): it is ingested again
    os.utime(a / "DONE", (later, later))
    assert requested(tick(bore, instance, None)) == [("ingest:L01-000000-a", "L01-000000-a")]


def test_sweep_schedule_requests_only_pending(env, launcher):
    bore, inbox, instance = env
    write_run(launcher, inbox, 0)
    write_run(launcher, inbox, 300)
    cat = bore.catalog()
    cat.failed("L01-000300-a", "already tried: bad data")
    when = datetime(2026, 12, 15, 2, 0, tzinfo=timezone.utc)
    with dg.build_schedule_context(instance=instance, scheduled_execution_time=when,
                                   resources={"bore": bore}) as ctx:
        out = d.after_campaign_sweep(ctx)
    assert [(r.run_key, r.partition_key) for r in out] == [("sweep:2026-12-15:L01-000000-a", "L01-000000-a")]
    assert "L01-000000-a" in instance.get_dynamic_partitions(d.RUNS.name)


def test_config_change_sensor_reprocesses_stale_runs(env, small_run, tmp_path):
    bore, inbox, instance = env
    ingest_run(small_run, Store(bore.store_dir), catalog=bore.catalog())
    with dg.build_sensor_context(instance=instance, resources={"bore": bore}) as ctx:
        assert not d.config_change_sensor(ctx).run_requests
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"deviation": {"bin_mm": 2.0}}))
    changed = d.BoreResource(store_dir=bore.store_dir, inbox_dir=bore.inbox_dir, config_path=str(cfg))
    with dg.build_sensor_context(instance=instance, resources={"bore": changed}) as ctx:
        out = d.config_change_sensor(ctx)
    h = changed.pipeline_config().hash()
    assert [(r.run_key, r.partition_key) for r in out.run_requests] == [(f"reprocess:L01-000300-a:{h}", "L01-000300-a")]
    assert out.run_requests[0].tags["bore/launcher"] == "L01"


def test_catalog_default_is_in_the_store(env):
    bore, _, _ = env
    assert Catalog(store_root=bore.store_dir).url.endswith("store/catalog.sqlite")


def test_demo_runs_through_dagster(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from pipelines.cli import app

    monkeypatch.delenv("BORE_CATALOG_URL", raising=False)
    r = CliRunner().invoke(app, ["demo", "--out", str(tmp_path / "demo"), "--frames", "30"])
    assert r.exit_code == 0, r.output
    assert r.stdout.count("ingested, checks 6/6 passed") == 3 and "fleet_job (wear_trends, maintenance_alerts): ok" in r.stdout
    assert "Region summary" in r.stdout and "dagster dev -m pipelines.definitions" in r.stdout
    with dg.DagsterInstance.from_config(str(tmp_path / "demo" / "dagster_home")) as inst:
        assert inst.get_runs_count(dg.RunsFilter(job_name="ingest_run_job", statuses=[dg.DagsterRunStatus.SUCCESS])) == 3
        assert sorted(inst.get_dynamic_partitions("bore_runs")) == ["L01-000000-a", "L01-000300-a", "L01-000600-a"]
    rows = Catalog(store_root=tmp_path / "demo" / "store").runs()
    assert [(x["status"], x["front_end"]) for x in rows] == [("ingested", "dagster")] * 3
