"""The inbox sensor by its cursor (a run requested once per delivery; a re-delivered run, e.g. a
refused one fixed, is ingested again), and what the UI shows of the checks per run (partitioned
checks, the run in their metadata, checks that did not run)."""
from __future__ import annotations

import json
import os
import shutil
import time

import dagster as dg
import pytest

from pipelines import service
from pipelines.config import load_pipeline_config
from pipelines.dagster import definitions as dd
from pipelines.dagster import run_assets as ra
from pipelines.dagster import sensors as ds
from pipelines.dagster.resources import BoreResource
from pipelines.precision import rounded
from tests.test_dagster import env, materialize_run, write_run  # noqa: F401  (env is a fixture)

pytestmark = pytest.mark.dagster


def tick(bore, instance, cursor):
    with dg.build_sensor_context(instance=instance, cursor=cursor) as ctx:
        return ds.make_inbox_sensor(bore)(ctx)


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
    assert sorted(json.loads(r5.cursor)["done"]) == [a.name, b.name, "L01-000600-a", "L01-000600-b"]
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
    store = bore.store()
    assert service.ingest_run(a, store, bore.catalog(store), load_pipeline_config(None)).ok
    r = tick(bore, instance, None)  # a fresh cursor over a run `bore ingest` already took
    assert requested(r) == [] and list(json.loads(r.cursor)["done"]) == [a.name]
    later = time.time() + 5  # the trolley re-delivers the run (a new DONE): it is ingested again
    os.utime(a / "DONE", (later, later))
    assert requested(tick(bore, instance, None)) == [(f"ingest:L01-000000-a:{int(later * 1e9)}", "L01-000000-a")]


def test_inbox_sensor_reads_a_cursor_of_the_earlier_format(env, launcher):
    bore, inbox, instance = env
    a = write_run(launcher, inbox, 0)
    r = tick(bore, instance, json.dumps({"seen": [a.name]}))  # handled before the upgrade: not again
    assert requested(r) == [] and a.name in json.loads(r.cursor)["done"]


def test_a_refused_run_redelivered_to_the_inbox_is_ingested(env, launcher):
    """The retry path: a run refused through the inbox (a damaged points.parquet) keeps its launcher
    in the catalog; fixed and re-delivered under the same run_id (a newer DONE), the inbox sensor
    requests it again with a new run key, and this time it is ingested."""
    bore, inbox, instance = env
    a = write_run(launcher, inbox, 0)
    good = (a / "points.parquet").read_bytes()
    (a / "points.parquet").write_bytes(good[:200])  # truncated in transfer
    defs = dd.build_definitions(bore)
    job = defs.resolve_job_def("ingest_run_job")

    def run_requests(result):
        for rr in result.run_requests:
            instance.add_dynamic_partitions(ra.RUNS.name, [rr.partition_key])
            job.execute_in_process(partition_key=rr.partition_key, instance=instance, raise_on_error=False,
                                   tags={"dagster/run_key": rr.run_key})
    r1 = tick(bore, instance, None)
    assert requested(r1) == [("ingest:L01-000000-a", "L01-000000-a")]
    run_requests(r1)
    row = bore.catalog().run(a.name)
    assert row["status"] == "failed" and "points.parquet" in row["reason"]
    assert str((a / "points.parquet").absolute()) in row["reason"]  # the reason names the file, absolute
    assert row["launcher_id"] == "L01" and row["shot_count"] == 0  # failed, and still under its launcher
    assert [r["run_id"] for r in bore.catalog().runs(launcher_id="L01")] == [a.name]
    r2 = tick(bore, instance, r1.cursor)
    assert requested(r2) == []  # the same delivery is not taken twice
    # fixed, and re-delivered: the DONE written again, last
    (a / "points.parquet").write_bytes(good)
    later = time.time() + 5
    os.utime(a / "DONE", (later, later))
    r3 = tick(bore, instance, r2.cursor)
    assert requested(r3) == [(f"ingest:L01-000000-a:{int(later * 1e9)}", "L01-000000-a")]
    run_requests(r3)
    row = bore.catalog().run(a.name)
    assert row["status"] == "ingested" and row["reason"] is None and row["attempts"] == 2
    assert bore.store().query("SELECT count(*) AS n FROM runs").to_pylist() == [{"n": 1}]
    assert requested(tick(bore, instance, r3.cursor)) == []


def test_checks_are_shown_per_run_and_those_that_did_not_run_say_so(env, launcher):
    """A run refused at registration (blocking ``registration_converged``): every check evaluation
    carries its partition and run id, numbers rounded; the deviation_grid and straightness checks did
    not run, and their records for this partition say so (planned in a failed run: Dagster resolves
    that to 'execution failed', not 'passed')."""
    bore, inbox, instance = env
    bore = BoreResource(store_dir=bore.store_dir, inbox_dir=bore.inbox_dir,
                        check_thresholds={"min_converged_fraction": 1.01})
    path = write_run(launcher, inbox, 300)
    res = materialize_run(bore, instance, path.name)
    assert not res.success
    evals = {e.check_name: e for e in res.get_asset_check_evaluations()}
    assert set(evals) == {"z_strictly_increasing", "frames_skipped", "registration_converged", "pose_determined",
                          "contour_distance"}
    for e in evals.values():
        assert e.partition == path.name and e.metadata["run_id"].value == path.name
    frac = evals["registration_converged"].metadata["converged_fraction"].value
    assert frac == rounded("converged_fraction", frac) and not evals["registration_converged"].passed
    records = {}
    for a in ra.PER_RUN:
        for key in a.check_keys:
            [rec] = instance.event_log_storage.get_asset_check_execution_history(key, limit=1)
            records[key.name] = rec
    assert {n: r.partition for n, r in records.items()} == {n: path.name for n in records}
    planned = {n for n, r in records.items() if r.status.value == "PLANNED"}
    # never evaluated: did not run
    assert planned == {"contour_coverage", "pose_consistency", "registration_consistent", "registration_noise",
                       "spot_visibility"}
    assert instance.get_run_by_id(records["contour_coverage"].run_id).status == dg.DagsterRunStatus.FAILURE
