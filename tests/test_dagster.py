"""The Dagster front end (``pipelines/dagster/``): definitions with the checks of ``pipelines.checks``;
the per-run assets on a temporary instance give the verdicts, reasons, catalog rows and tables of
``service.ingest_run``; blocking and warning checks; retries; re-materialisation; the fleet asset
sensor and the inbox sensor by their cursors; the sweep; config changes; ``bore demo``'s path."""
from __future__ import annotations

import json
from collections import Counter
from datetime import datetime, timezone

import dagster as dg
import numpy as np
import pyarrow.parquet as pq
import pytest

from pipelines import checks, processing, service
from pipelines.config import load_pipeline_config
from pipelines.dagster import definitions as dd
from pipelines.dagster import run_assets as ra
from pipelines.dagster import sensors as ds
from pipelines.dagster.fleet_assets import FLEET
from pipelines.dagster.resources import BoreResource
from pipelines.settings import Settings, open_catalog
from sensors.runformat import run_id_for
from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.store import Store

pytestmark = pytest.mark.dagster

SMALL = ScanConfig(n_frames=60, points_per_frame=600)
CHECK_NAMES = {c.name for c in checks.CHECKS}  # every check of pipelines/checks.py is a Dagster asset check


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
    bore = BoreResource(store_dir=str(tmp_path / "store"), inbox_dir=str(inbox))
    with dg.instance_for_test() as instance:  # a temporary on-disk instance
        yield bore, inbox, instance


def materialize_run(bore, instance, run_id, **kw):
    instance.add_dynamic_partitions(ra.RUNS.name, [run_id])
    return dg.materialize(ra.PER_RUN, partition_key=run_id, instance=instance, resources={"bore": bore},
                          raise_on_error=False, **kw)


def cli_ingest(path, store_dir, thresholds=checks.CheckThresholds()):
    """The CLI's path over the same run: ``service.ingest_run`` into its own store and catalog."""
    store = Store(store_dir)
    catalog = open_catalog(store, Settings(store=str(store_dir)))
    return service.ingest_run(path, store, catalog, load_pipeline_config(None), front_end="cli",
                              thresholds=thresholds), store, catalog


def meta(result, key):
    [ev] = [e for e in result.get_asset_materialization_events() if e.asset_key == dg.AssetKey(key)]
    return {k: v.value for k, v in ev.materialization.metadata.items()}


def steps(result, kind):
    return Counter(e.step_key for e in result.all_events if e.event_type_value == kind)


def materialised(result):
    return {e.asset_key.to_user_string() for e in result.get_asset_materialization_events()}


def verdicts(result):
    """check name -> pass / warn / fail, as Dagster recorded them."""
    failed = {dg.AssetCheckSeverity.ERROR: "fail", dg.AssetCheckSeverity.WARN: "warn"}
    return {c.check_name: "pass" if c.passed else failed[c.severity] for c in result.get_asset_check_evaluations()}


SAME_ROW = ("status", "reason", "launcher_id", "shot_count", "n_frames", "n_frames_skipped", "rms_median_um", "config_hash")


def assert_same_row(a: dict, b: dict):  # the catalog rows, with the verdicts (Catalog.record_checks)
    assert {k: a[k] for k in SAME_ROW} == {k: b[k] for k in SAME_ROW}
    assert sorted(json.dumps(c, sort_keys=True) for c in a["checks"]) == \
        sorted(json.dumps(c, sort_keys=True) for c in b["checks"]) != []


def test_definitions_load():
    dg.Definitions.validate_loadable(dd.defs)
    repo = dd.defs.get_repository_def()
    keys = {k.to_user_string() for k in repo.asset_graph.get_all_asset_keys()}
    assert keys == {"validated_run", "registered_poses", "deviation_grid", "straightness", "region_summary",
                    "stored_run", "wear_trends", "maintenance_alerts", "inspections"}
    for job in ("ingest_run_job", "reprocess_launcher_job", "fleet_job", "ingest_run_multiprocess_job"):
        assert dd.defs.resolve_job_def(job) is not None
    assert {s.name for s in repo.sensor_defs} == {"inbox_sensor", "fleet_sensor", "config_change_sensor"}
    assert isinstance(repo.get_sensor_def("fleet_sensor"), dg.MultiAssetSensorDefinition)
    assert [s.name for s in repo.schedule_defs] == ["after_campaign_sweep"]
    # the checks are pipelines.checks.CHECKS, with their stages, descriptions and blocking flags
    specs = {(s.name, s.asset_key.to_user_string(), s.description, s.blocking)
             for a in ra.PER_RUN for s in a.check_specs}
    assert specs == {(c.name, c.stage, c.description, c.blocking) for c in checks.CHECKS}
    assert {s[0] for s in specs} == CHECK_NAMES
    assert [c.blocking for c in checks.CHECKS if c.stage == "deviation_grid"] == [True, False, True, False]  # issue 12


def test_parallel_job_is_rebuilt_from_its_module():
    """What the multiprocess executor's step processes load: the job rebuilt from the settings."""
    job = dg.reconstructable(dd.reconstruct_parallel_ingest_job).get_definition()
    assert (job.name, job.executor_def.name) == ("ingest_run_multiprocess_job", "multiprocess")


def test_every_asset_materialises_and_equals_service_ingest(env, launcher, tmp_path):
    bore, inbox, instance = env
    path = write_run(launcher, inbox, 300)
    res = materialize_run(bore, instance, path.name)
    assert res.success
    assert materialised(res) == {"validated_run", "registered_poses", "deviation_grid", "straightness",
                                 "region_summary", "stored_run"}
    got = verdicts(res)
    assert set(got) == CHECK_NAMES and set(got.values()) == {"pass"}, got
    v = meta(res, "validated_run")
    assert v["frames"] == 60 and v["frames_skipped"] == 0 and v["points"] > 30000
    r = meta(res, "registered_poses")
    assert 5.0 < r["rms_median_um"] < 15.0 and r["converged_fraction"] == 1.0  # 10 um noise
    s = meta(res, "stored_run")
    assert s["frames"] == 60 and s["frames_skipped"] == 0 and s["launcher_id"] == "L01"
    assert s["worst_deviation_um"] == pytest.approx(meta(res, "deviation_grid")["worst_deviation_um"])
    row = bore.catalog().run(path.name)
    assert row["status"] == "ingested" and row["front_end"] == "dagster" and row["n_frames"] == 60
    # one service, two front ends: the CLI's path gives the same verdicts, catalog row and tables
    rep, other, other_cat = cli_ingest(path, tmp_path / "cli-store")
    assert rep.ok and {c.name: c.verdict for c in rep.checks} == got
    assert_same_row(row, other_cat.run(path.name))
    for table in ("poses", "deviation", "straightness", "region_summary"):
        a = pq.read_table(Store(bore.store_dir).run_paths(path.name)[0] / f"{table}.parquet")
        b = pq.read_table(other.run_paths(path.name)[0] / f"{table}.parquet")
        assert a.equals(b), table
    # the fleet assets over the stored run: the store's alerts (limits file) mirrored into the catalog
    fleet = dg.materialize(ra.PER_RUN + FLEET, selection=FLEET, instance=instance, resources={"bore": bore})
    assert fleet.success
    assert meta(fleet, "wear_trends")["runs_in_store"] == 1 and meta(fleet, "wear_trends")["launcher_ids"] == "L01"
    active = bore.catalog().alerts(active_only=True)
    open_in_store = Store(bore.store_dir).query("SELECT count(*) AS n FROM alerts WHERE status = 'open'").column(0)[0].as_py()
    assert len(active) == open_in_store == meta(fleet, "maintenance_alerts")["limits_active"]
    assert all(a["source"] == "limits" for a in active)  # the one alert engine
    seen = meta(fleet, "inspections")  # what happened to every run, as a Markdown table
    assert seen["runs"] == 1 and seen["runs ingested"] == 1 and f"| {path.name} | L01 | 300 | ingested" in seen["inspections"]


def test_fleet_sensor_by_cursor(env, launcher):
    bore, inbox, instance = env
    defs = dd.build_definitions(bore)
    for shots in (0, 300):
        assert materialize_run(bore, instance, write_run(launcher, inbox, shots).name).success

    def tick(cursor=None):
        ctx = dg.build_multi_asset_sensor_context(monitored_assets=[ds.STORED_RUN], instance=instance,
                                                  definitions=defs, cursor=cursor)
        return ds.fleet_sensor(ctx), ctx.cursor

    # an ingest run still running: wait, consuming nothing
    busy = instance.add_run(dg.DagsterRun(job_name="ingest_run_job", run_id="busy-ingest",
                                          status=dg.DagsterRunStatus.STARTED))
    waiting, cursor = tick()
    assert isinstance(waiting, dg.SkipReason) and "waiting for 1 ingest run" in waiting.skip_message
    instance.delete_run(busy.run_id)
    # the two stored runs give ONE request, naming their launcher
    req, cursor = tick(cursor)
    assert isinstance(req, dg.RunRequest), req
    assert req.run_config["ops"]["wear_trends"]["config"]["launchers"] == ["L01"]
    assert req.run_config["ops"]["maintenance_alerts"]["config"]["launchers"] == ["L01"]
    assert req.run_key.startswith("fleet:")
    # evaluated again from its cursor: nothing new, no request
    again, cursor2 = tick(cursor)
    assert isinstance(again, dg.SkipReason) and cursor2 == cursor
    # the request runs: the fleet assets of L01
    res = defs.resolve_job_def("fleet_job").execute_in_process(instance=instance, run_config=req.run_config)
    assert res.success and meta(res, "wear_trends")["launcher_ids"] == "L01"
    assert meta(res, "wear_trends")["runs_in_store"] == 2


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


def test_broken_run_fails_in_catalog_and_store_untouched(env, launcher, tmp_path):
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
    rep, _, other_cat = cli_ingest(path, tmp_path / "cli-store")  # the same reason from the CLI's path
    assert not rep.ok and other_cat.run(path.name)["reason"] == row["reason"]


def test_failed_blocking_check_stops_downstream(env, launcher, tmp_path):
    bore, inbox, instance = env
    strict = {"min_coverage_median": 0.99}  # contour coverage (blocking): ~0.5 with 600 points a frame
    bore = BoreResource(store_dir=bore.store_dir, inbox_dir=bore.inbox_dir, check_thresholds=strict)
    path = write_run(launcher, inbox, 300)
    res = materialize_run(bore, instance, path.name)
    assert not res.success
    assert verdicts(res)["contour_coverage"] == "fail"
    assert materialised(res) == {"validated_run", "registered_poses", "deviation_grid", "straightness"}
    started = steps(res, "STEP_START")
    assert "region_summary" not in started and "stored_run" not in started
    row = bore.catalog().run(path.name)
    assert row["status"] == "failed" and row["reason"].startswith("check deviation_grid.contour_coverage failed")
    assert Store(bore.store_dir).run_paths(path.name) == []
    # the CLI's path refuses the run for the same check, with the same reason
    rep, _, other_cat = cli_ingest(path, tmp_path / "cli-store", checks.CheckThresholds(**strict))
    assert not rep.ok and rep.reason == row["reason"]
    assert_same_row(row, other_cat.run(path.name))


def test_registration_noise_is_a_warning(env, launcher):
    bore, inbox, instance = env
    bore = BoreResource(store_dir=bore.store_dir, inbox_dir=bore.inbox_dir,
                        check_thresholds={"max_noise_median_um": 0.1})  # every run "noisy"
    path = write_run(launcher, inbox, 0)
    res = materialize_run(bore, instance, path.name)
    assert res.success and verdicts(res)["registration_noise"] == "warn"
    assert bore.catalog().run(path.name)["status"] == "ingested"


def test_transient_failure_is_retried(env, launcher, monkeypatch):
    bore, inbox, instance = env
    path = write_run(launcher, inbox, 0)
    real, calls = processing.register_run, []

    def flaky(run, config):
        calls.append(1)
        if len(calls) == 1:
            raise OSError("NFS hiccup")
        return real(run, config)

    monkeypatch.setattr(processing, "register_run", flaky)
    res = materialize_run(bore, instance, path.name)
    assert res.success and len(calls) == 2
    assert steps(res, "STEP_UP_FOR_RETRY") == Counter({"registered_poses": 1})
    assert bore.catalog().run(path.name)["status"] == "ingested"


def test_unexpected_failure_recorded_after_the_last_retry(env, launcher, monkeypatch):
    bore, inbox, instance = env
    path = write_run(launcher, inbox, 0)

    def broken(run, config):
        raise OSError("disk gone")

    monkeypatch.setattr(processing, "register_run", broken)
    res = materialize_run(bore, instance, path.name)
    assert not res.success
    assert steps(res, "STEP_UP_FOR_RETRY") == Counter({"registered_poses": ra.MAX_RETRIES})
    row = bore.catalog().run(path.name)
    assert row["status"] == "failed" and "OSError" in row["reason"] and "disk gone" in row["reason"]


def test_sweep_schedule_requests_only_pending(env, launcher):
    bore, inbox, instance = env
    write_run(launcher, inbox, 0)
    write_run(launcher, inbox, 300)
    bore.catalog().failed("L01-000300-a", "already tried: bad data")
    when = datetime(2026, 12, 15, 2, 0, tzinfo=timezone.utc)
    with dg.build_schedule_context(instance=instance, scheduled_execution_time=when,
                                   resources={"bore": bore}) as ctx:
        out = ds.after_campaign_sweep(ctx)
    assert [(r.run_key, r.partition_key) for r in out] == [("sweep:2026-12-15:L01-000000-a", "L01-000000-a")]
    assert "L01-000000-a" in instance.get_dynamic_partitions(ra.RUNS.name)


def test_config_change_sensor_reprocesses_stale_runs(env, small_run, tmp_path):
    bore, inbox, instance = env
    store = bore.store()
    assert service.ingest_run(small_run, store, bore.catalog(store), load_pipeline_config(None)).ok
    with dg.build_sensor_context(instance=instance, resources={"bore": bore}) as ctx:
        assert not ds.config_change_sensor(ctx).run_requests
    cfg = tmp_path / "cfg.json"
    cfg.write_text(json.dumps({"deviation": {"bin_mm": 2.0}}))
    changed = BoreResource(store_dir=bore.store_dir, inbox_dir=bore.inbox_dir, config_path=str(cfg))
    with dg.build_sensor_context(instance=instance, resources={"bore": changed}) as ctx:
        out = ds.config_change_sensor(ctx)
    h = load_pipeline_config(cfg).hash()
    assert [(r.run_key, r.partition_key) for r in out.run_requests] == [(f"reprocess:L01-000300-a:{h}", "L01-000300-a")]
    assert out.run_requests[0].tags["bore/launcher"] == "L01"


def test_resource_from_settings_and_catalog_in_the_store(env, monkeypatch, tmp_path):
    bore, _, _ = env
    assert bore.catalog().url.endswith("store/catalog.sqlite")  # default: SQLite inside the store
    monkeypatch.setenv("BORE_STORE", str(tmp_path / "s"))
    monkeypatch.setenv("BORE_INBOX", str(tmp_path / "i"))
    monkeypatch.setenv("BORE_LIMITS", str(tmp_path / "limits.toml"))
    r = BoreResource.from_settings()
    assert (r.store_dir, r.inbox_dir, r.limits_path) == tuple(str(tmp_path / n) for n in ("s", "i", "limits.toml"))


def test_in_process_run_of_an_inbox(tmp_path, launcher, monkeypatch):
    """What `bore demo` calls: inbox sensor -> ingest_run_job per run -> fleet sensor -> fleet_job."""
    from pipelines.dagster.in_process import run_inbox_in_process

    monkeypatch.delenv("BORE_CATALOG_URL", raising=False)
    inbox, home = tmp_path / "inbox", tmp_path / "dagster_home"
    for shots in (0, 300, 600):
        write_run(launcher, inbox, shots)
    lines = list(run_inbox_in_process(inbox, tmp_path / "store", home))
    # every run ingested (no blocking check failed; the catalog says so below); a warning may be
    # raised: the 600-shot run's 600-point frames state their offset to +-21.6 um (p95), over
    # pose_determined's 20 um
    assert sum("ingested, checks" in x for x in lines) == 3, lines
    assert sum(f"ingested, checks {len(checks.CHECKS)}/{len(checks.CHECKS)} passed" in x for x in lines) >= 2, lines
    assert lines[-1] == "fleet_job (wear_trends, maintenance_alerts): ok"
    with dg.DagsterInstance.from_config(str(home)) as inst:
        assert inst.get_runs_count(dg.RunsFilter(job_name="ingest_run_job", statuses=[dg.DagsterRunStatus.SUCCESS])) == 3
        [fleet] = inst.get_run_records(dg.RunsFilter(job_name="fleet_job"))
        assert fleet.dagster_run.run_config["ops"]["wear_trends"]["config"]["launchers"] == ["L01"]
        assert sorted(inst.get_dynamic_partitions("bore_runs")) == ["L01-000000-a", "L01-000300-a", "L01-000600-a"]
    rows = open_catalog(Store(tmp_path / "store"), Settings()).runs()
    assert [(x["status"], x["front_end"]) for x in rows] == [("ingested", "dagster")] * 3
