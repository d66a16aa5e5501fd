"""What starts runs: the inbox sensor (a complete run lands), the fleet sensor (an asset sensor on
``stored_run``), the config-change sensor (the stage settings changed) and the nightly sweep."""
# no `from __future__ import annotations`: Dagster reads the context/config/resource annotations
import json
import warnings
from pathlib import Path

import dagster as dg

from sensors.runformat import peek_meta, peek_run_id

from .fleet_assets import fleet_run_config
from .jobs import INGEST_JOBS, fleet_job, ingest_job, reprocess_job
from .resources import BoreResource
from .run_assets import RUNS

STORED_RUN = dg.AssetKey("stored_run")
IN_PROGRESS = [dg.DagsterRunStatus.QUEUED, dg.DagsterRunStatus.NOT_STARTED, dg.DagsterRunStatus.STARTING,
               dg.DagsterRunStatus.STARTED]
MAX_EVENTS_PER_TICK = 1000
#: How often each sensor looks (s). Dagster's sensor daemon wakes every 5 s
#: (``dagster._daemon.sensor.MIN_INTERVAL_LOOP_TIME``) and ticks a sensor once its minimum interval has
#: passed since its last tick began. A tick begins a little after its wake-up, so a minimum of exactly
#: 10 s has not quite passed at the second wake-up after it, and the sensor ticked every 10-15 s (13 s
#: on average, measured), not 10. A minimum one second short of each of these makes the spacing what
#: it says: every second wake-up for the inbox.
INBOX_TICK_S, FLEET_TICK_S, CONFIG_TICK_S = 10, 30, 300


def _every(seconds: int) -> int:
    """``minimum_interval_seconds`` of a sensor that should tick every ``seconds`` (a multiple of 5)."""
    return seconds - 1


def complete_runs(inbox: Path) -> list[tuple[str, Path, dict]]:
    """(run_id, folder, run.json) of every complete run (``DONE`` present) in the inbox, by name. The
    run_id follows ``sensors.runformat.peek_run_id`` (run.json's, else the folder name)."""
    if not inbox.is_dir():
        return []
    return [(peek_run_id(d), d.absolute(), peek_meta(d))
            for d in sorted(p for p in inbox.iterdir() if p.is_dir()) if (d / "DONE").exists()]


def _record_received(cat, rid: str, path: Path, doc: dict) -> None:
    def typed(key, kind):
        v = doc.get(key)
        return v if isinstance(v, kind) and not isinstance(v, bool) else None

    cat.received(rid, str(path), typed("launcher_id", str), typed("shot_count", int), typed("campaign", str))


def _done_mtime(path: Path) -> float:
    return (path / "DONE").stat().st_mtime


def _read_cursor(cursor: str | None) -> tuple[dict[str, float], set[str]]:
    """The inbox cursor: run id -> the DONE mtime last handled; and the run ids of a cursor of the
    earlier format (a list, ``{"seen": [...]}``), taken as handled at their present DONE."""
    doc = json.loads(cursor) if cursor else {}
    return {k: float(v) for k, v in doc.get("done", {}).items()}, set(doc.get("seen", []))


def make_inbox_sensor(bore: BoreResource | None = None, job=ingest_job) -> dg.SensorDefinition:
    """The inbox sensor over ``bore`` (None: the process settings' locations at each tick,
    ``BoreResource.from_settings()``), requesting ``job``.

    The resource is bound here, not asked of Dagster's resources: for a sensor that names a resource
    Dagster builds the instance at every tick (``DagsterInstance.from_ref``: its SQLite storages, each
    checking its schema's migrations), ~43 ms of CPU in the code server, six ticks a minute, for a
    tick that only lists the inbox and looks runs up in the catalog. The fleet sensor needs the
    instance (its materialisations) and the config-change sensor ticks every 5 min: they keep theirs."""

    @dg.sensor(name="inbox_sensor", job=job, minimum_interval_seconds=_every(INBOX_TICK_S),
               default_status=dg.DefaultSensorStatus.RUNNING, description=_INBOX_DOC)
    def inbox_sensor(context: dg.SensorEvaluationContext):
        return inbox_tick(context, bore if bore is not None else BoreResource.from_settings())

    return inbox_sensor


_INBOX_DOC = """Watches the inbox for complete runs (DONE present): adds their partitions and requests their
ingestion once per delivery. The cursor holds, per run id, the modification time of the DONE it
handled, so a run is requested once, one that lands while a tick runs is picked up by the next
tick (nothing is skipped by time), and a run **re-delivered** under the same run_id (the trolley
or an operator writes a newer DONE, e.g. after fixing a refused run) is requested again, with
run key ``ingest:<run_id>:<DONE mtime ns>`` (the first delivery's is ``ingest:<run_id>``). A
delivery the catalog shows finished (ingested or failed) after its DONE was written is not
requested (e.g. when the cursor starts empty over runs `bore ingest` or the demo took)."""


def inbox_tick(context: dg.SensorEvaluationContext, bore: BoreResource) -> dg.SensorResult:
    """One tick of the inbox sensor (:data:`_INBOX_DOC`) over ``bore``'s inbox and catalog."""
    handled, legacy = _read_cursor(context.cursor)
    new, cat = [], None
    for rid, path, doc in complete_runs(Path(bore.inbox_dir)):
        if rid in {n for n, _, _ in new}:
            continue
        done = _done_mtime(path)
        if rid in legacy and rid not in handled:
            handled[rid] = done
        before = handled.get(rid)
        if before is not None and done <= before:
            continue
        cat = cat or bore.catalog()
        row = cat.run(rid)
        # the latest attempt's end (a failed re-ingest of a stored run leaves its status ingested)
        status = row and (row.get("last_attempt_status") or row["status"])
        ended = row and (row.get("last_attempt_finished_at") or row["finished_at"])
        finished = status in ("ingested", "failed") and ended is not None
        if finished and ended.timestamp() > done:
            handled[rid] = done  # this delivery was taken already (by `bore ingest`, the demo, or a lost cursor)
            continue
        _record_received(cat, rid, path, doc)
        key = f"ingest:{rid}:{int(done * 1e9)}" if before is not None or finished else f"ingest:{rid}"
        new.append((rid, path, key))
        handled[rid] = done
    cursor = json.dumps({"done": dict(sorted(handled.items()))})
    if not new:
        return dg.SensorResult(skip_reason="no new complete runs in the inbox", cursor=cursor)
    return dg.SensorResult(
        run_requests=[dg.RunRequest(run_key=key, partition_key=rid, tags={"bore/source": str(p)})
                      for rid, p, key in new],
        dynamic_partitions_requests=[RUNS.build_add_request(sorted({rid for rid, _, _ in new}))],
        cursor=cursor)


def _launcher_of(record) -> str | None:
    entry = record.asset_materialization.metadata.get("launcher_id") if record.asset_materialization else None
    value = getattr(entry, "value", entry)
    return value if isinstance(value, str) and value else None


# A multi-asset sensor, not ``dg.asset_sensor``: the latter sees only the latest materialisation and
# advances its cursor on every tick (a skip included), so it could neither collect a burst's launchers
# nor wait for the burst to finish. Dagster 1.13 marks multi_asset_sensor "superseded" by Declarative
# Automation except where "a specific job must be targeted" (here: fleet_job with run config).
with warnings.catch_warnings():
    warnings.simplefilter("ignore", dg.SupersessionWarning)

    @dg.multi_asset_sensor(monitored_assets=[STORED_RUN], job=fleet_job,
                           minimum_interval_seconds=_every(FLEET_TICK_S),
                           default_status=dg.DefaultSensorStatus.RUNNING)
    def fleet_sensor(context: dg.MultiAssetSensorEvaluationContext):
        """After runs are stored, refresh the wear trends and maintenance alerts of their launchers: reads
        the ``stored_run`` materialisations since its cursor, collects their ``launcher_id`` metadata and
        requests one ``fleet_job`` naming those launchers (every launcher when one is unknown). While
        ingest runs are still queued or running it waits without consuming, so that a campaign's burst of
        runs gives one refresh, not one per run."""
        return _fleet_tick(context)


def _fleet_tick(context: dg.MultiAssetSensorEvaluationContext):
    """One tick of fleet_sensor."""
    records = list(context.materialization_records_for_key(STORED_RUN, limit=MAX_EVENTS_PER_TICK))
    if not records:
        return dg.SkipReason("no run stored since the last refresh")
    busy = sum(context.instance.get_runs_count(dg.RunsFilter(job_name=j.name, statuses=IN_PROGRESS))
               for j in INGEST_JOBS)
    if busy:
        return dg.SkipReason(f"{len(records)} run(s) stored; waiting for {busy} ingest run(s) to finish")
    found = [_launcher_of(r) for r in records]
    launchers = [] if None in found else sorted(set(found))
    for r in records:  # every record consumed (none left as a trailing unconsumed partition event)
        context.advance_cursor({STORED_RUN: r})
    return dg.RunRequest(run_key=f"fleet:{records[-1].storage_id}", run_config=fleet_run_config(launchers),
                         tags={"bore/launchers": ",".join(launchers) or "*"})


@dg.sensor(job=reprocess_job, minimum_interval_seconds=_every(CONFIG_TICK_S),
           default_status=dg.DefaultSensorStatus.RUNNING)
def config_change_sensor(context: dg.SensorEvaluationContext, bore: BoreResource):
    """When the effective configuration changes (BORE_CONFIG), re-process every ingested run whose stored
    config hash differs, launcher by launcher (run_key reprocess:<run_id>:<hash>, so once per change)."""
    current = bore.pipeline_config().hash()
    stale = [r for r in bore.catalog().runs(status="ingested") if r["config_hash"] != current]
    if not stale:
        return dg.SensorResult(skip_reason=f"every ingested run has config {current}")
    return dg.SensorResult(
        run_requests=[dg.RunRequest(run_key=f"reprocess:{r['run_id']}:{current}", partition_key=r["run_id"],
                                    tags={"bore/launcher": str(r["launcher_id"]), "bore/config_hash": current})
                      for r in stale],
        dynamic_partitions_requests=[RUNS.build_add_request([r["run_id"] for r in stale])])


@dg.schedule(job=ingest_job, cron_schedule="0 2 * * *", execution_timezone="UTC",
             default_status=dg.DefaultScheduleStatus.STOPPED)
def after_campaign_sweep(context: dg.ScheduleEvaluationContext, bore: BoreResource):
    """Nightly sweep after a campaign: any complete run in the inbox that the catalog does not show as
    ingested or failed (missed, interrupted or stuck) is (re)requested, once per night."""
    cat, day = bore.catalog(), context.scheduled_execution_time.strftime("%Y-%m-%d")
    pending = []
    for rid, path, doc in complete_runs(Path(bore.inbox_dir)):
        row = cat.run(rid)
        if row is None or row["status"] in ("received", "processing", "interrupted"):
            _record_received(cat, rid, path, doc)
            pending.append(rid)
    if not pending:
        return dg.SkipReason("nothing pending in the inbox")
    context.instance.add_dynamic_partitions(RUNS.name, pending)
    return [dg.RunRequest(run_key=f"sweep:{day}:{rid}", partition_key=rid) for rid in pending]


def all_sensors(bore: BoreResource | None = None) -> list[dg.SensorDefinition]:
    """The code location's sensors, the inbox's over ``bore`` (:func:`make_inbox_sensor`)."""
    return [make_inbox_sensor(bore), fleet_sensor, config_change_sensor]


SENSORS = all_sensors()  # the inbox's over the process settings' locations
SCHEDULES = [after_campaign_sweep]
