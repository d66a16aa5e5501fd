"""Fleet-level datasets: results across runs, recomputed after each ingest for the launcher touched.

Each is partitioned by launcher: every write of a launcher's results is a write-once folder
``fleet/launcher_id=<launcher>/v=<version>/`` holding one Parquet file per dataset it replaced, named
by the manifest (storage/manifest.py, docs/storage.md); the view of a dataset reads every launcher's
current file. The datasets (this module's :data:`FLEET_SCHEMAS` is their registry):

    wear_trends         one row per launcher, region and metric (view ``wear_trends``)
    alerts              one row per alert episode, open or cleared (view ``alerts``)
    findings            changes between consecutive inspections (view ``findings``)
    wear_rate_map       wear rate per (z, s) cell of the common grid (view ``wear_rate_map``)
    maintenance_plan    per region and metric with limits: forecast to each level, urgency, suggested
                        next inspection (view ``maintenance_plan``)
    events              local features far beyond their region's level, followed through the runs
    epochs              one row per launcher and comparable epoch (view ``epochs``)
    epoch_trends        the trends of every epoch (view ``epoch_trends``); ``wear_trends`` holds the
                        current epoch's
    fleet_state         one row per launcher: its last refresh, what it covered (view ``fleet_state``;
                        view ``fleet_status`` says whether it is stale)

Beside them a launcher has private files (names starting with ``_``, no view): ``_refresh``, what
the incremental refresh carries from one refresh to the next (pipelines/fleet_carry.py).

Comparable epochs (runs sharing design profile and contour bins) are pipelines/epochs.py's: trends,
findings and the wear-rate map carry the ``epoch`` they belong to.

Alerts and findings point at a place in the bore with the same :data:`LOCATION` columns: the run it
was seen in, its frame, ``z_mm`` from the breech datum, ``s_mm`` along the contour (null when it is
the whole cross-section, e.g. straightness) and the region; events carry ``z_mm``, ``s_mm`` and the
region too.

Files written before a column was added still read: :func:`conform` fills it with nulls.
"""
from __future__ import annotations

import pyarrow as pa

F64, STR, I64, TS = pa.float64(), pa.string(), pa.int64(), pa.timestamp("us", tz="UTC")

_TRENDS = [
    ("launcher_id", STR), ("region", STR), ("metric", STR), ("rate_um_per_shot", F64), ("n_runs", I64),
    ("rate_low_um_per_shot", F64), ("rate_high_um_per_shot", F64), ("confidence", F64),
    ("intercept_um", F64), ("residual_sd_um", F64), ("p_value", F64), ("significant", pa.bool_()),
    ("first_shot_count", I64), ("last_shot_count", I64), ("latest_value_um", F64),
    ("limit_level", STR), ("threshold_um", F64), ("forecast_shot_count", F64),
    ("forecast_low_shot_count", F64), ("forecast_high_shot_count", F64), ("status", STR),
    ("since_maintenance_shot_count", I64),
    # the comparable epoch (pipelines/epochs.py) the trend is of
    ("epoch", STR), ("profile_name", STR), ("bin_mm", F64), ("current_epoch", pa.bool_()),
]

#: Where something is: run, frame, z (mm from the breech datum), s (mm along the contour), region.
LOCATION: list[tuple[str, pa.DataType]] = [("run_id", STR), ("frame", I64), ("z_mm", F64), ("s_mm", F64),
                                           ("region", STR)]
_LOC_EXTRA = LOCATION[1:4]  # frame, z_mm, s_mm: run_id and region are already in alerts and findings

#: Per level of the plan: forecast shot count, its 90 % interval, the level's threshold.
_PLAN_LEVELS = [(f"{lv}_{c}", t) for lv in ("watch", "warning", "limit")
                for c, t in (("um", F64), ("shot_count", F64), ("low_shot_count", F64), ("high_shot_count", F64))]

FLEET_SCHEMAS: dict[str, pa.Schema] = {
    "wear_trends": pa.schema(_TRENDS),
    "alerts": pa.schema([
        ("launcher_id", STR), ("run_id", STR), ("region", STR), ("metric", STR), ("level", STR),
        ("value", F64), ("threshold", F64), ("message", STR), ("kind", STR), ("status", STR),
        ("shot_count", I64), ("raised_run_id", STR), ("raised_shot_count", I64), ("max_level", STR),
        ("cleared_run_id", STR), ("cleared_shot_count", I64), ("cleared_value", F64), ("limits_source", STR),
        *_LOC_EXTRA,
    ]),
    "findings": pa.schema([
        ("launcher_id", STR), ("run_id", STR), ("previous_run_id", STR), ("shot_count", I64),
        ("previous_shot_count", I64), ("kind", STR), ("region", STR),
        ("z_min_mm", F64), ("z_max_mm", F64), ("s_min_mm", F64), ("s_max_mm", F64),
        ("z_peak_mm", F64), ("s_peak_mm", F64), ("n_cells", I64), ("area_mm2", F64),
        ("depth_um", F64), ("volume_mm3", F64), ("threshold_um", F64),
        *_LOC_EXTRA,
        # support (analytics.findings): measured cells of the later run that confirm the change
        ("n_frames", I64), ("n_measured", I64), ("noise_um", F64), ("snr", F64), ("epoch", STR),
    ]),
    "wear_rate_map": pa.schema([
        ("launcher_id", STR), ("z_mm", F64), ("s_mm", F64), ("region", STR),
        ("rate_um_per_shot", F64), ("n_runs", I64), ("latest_um", F64), ("epoch", STR),
    ]),
    "epochs": pa.schema([
        ("launcher_id", STR), ("epoch", STR), ("current", pa.bool_()), ("profile_name", STR),
        ("profile_sha256", STR), ("bin_mm", F64), ("step_mm", F64), ("n_runs", I64),
        ("first_run_id", STR), ("first_shot_count", I64), ("last_run_id", STR), ("last_shot_count", I64),
        ("since_maintenance_shot_count", I64),
    ]),
    "epoch_trends": pa.schema(_TRENDS),
    "fleet_state": pa.schema([
        ("launcher_id", STR), ("state", STR), ("started_at", TS), ("finished_at", TS), ("owner", STR),
        ("n_runs", I64), ("runs_fingerprint", STR), ("last_run_id", STR), ("current_epoch", STR),
        ("n_epochs", I64), ("limits_source", STR), ("reason", STR),
    ]),
    "events": pa.schema([
        ("launcher_id", STR), ("event_id", STR), ("kind", STR), ("region", STR),
        ("z_mm", F64), ("s_mm", F64), ("z_min_mm", F64), ("z_max_mm", F64), ("s_min_mm", F64), ("s_max_mm", F64),
        ("area_mm2", F64), ("depth_um", F64), ("deviation_um", F64), ("n_cells", I64), ("n_frames", I64),
        ("first_run_id", STR), ("first_shot_count", I64), ("last_run_id", STR), ("last_shot_count", I64),
        ("n_runs_seen", I64), ("persists", pa.bool_()), ("cleared_run_id", STR), ("cleared_shot_count", I64),
    ]),
    "maintenance_plan": pa.schema([
        ("launcher_id", STR), ("urgency", I64), ("region", STR), ("metric", STR), ("run_id", STR),
        ("shot_count", I64), ("value_um", F64), ("level", STR), ("next_level", STR),
        ("rate_um_per_shot", F64), ("rate_low_um_per_shot", F64), ("rate_high_um_per_shot", F64),
        *_PLAN_LEVELS,
        ("next_level_shot_count", F64), ("next_level_low_shot_count", F64), ("next_level_high_shot_count", F64),
        ("forecast_status", STR), ("next_inspection_shot_count", F64), ("next_inspection_rule", STR),
        ("since_maintenance_shot_count", I64), ("n_runs", I64),
    ]),
}

#: A launcher's stored runs in one text (count and an md5 of every run id with the time it was
#: stored): what a refresh covered (``fleet_state.runs_fingerprint``) against what is stored now.
#: The same SQL gives both, so they are equal exactly when no run was stored, replaced, moved or
#: removed since. (``first(... ORDER BY ...)``, not ``arg_max`` over a tuple: DuckDB 1.0 has no
#: arg_max on a STRUCT, and users open ``bore.duckdb`` with any DuckDB pyproject.toml allows.)
RUNS_FINGERPRINT_SQL = (
    "SELECT launcher_id, count(*) AS n_runs, coalesce(md5(string_agg(run_id || '@' || "
    "coalesce(CAST(epoch_us(ingested_at) AS VARCHAR), ''), ',' ORDER BY run_id)), '') AS runs_fingerprint, "
    "first(run_id ORDER BY shot_count DESC, started_at DESC, run_id DESC) AS last_run_id FROM runs GROUP BY launcher_id")

#: Views over the fleet datasets (created after them, ``storage.base.VIEW_SQL``). ``fleet_status``:
#: one row per launcher with runs or a refresh state; ``stale`` when its fleet datasets do not show
#: its stored runs as they are now (``stale_reason`` says why), ``runs_changed`` when runs were
#: stored, replaced, moved or removed since its last refresh.
FLEET_VIEW_SQL: dict[str, str] = {
    "fleet_status": (
        f"SELECT coalesce(s.launcher_id, r.launcher_id) AS launcher_id, s.state, s.started_at, s.finished_at, "
        f"s.owner, s.n_runs AS covered_n_runs, coalesce(r.n_runs, 0) AS n_runs, s.last_run_id AS covered_last_run_id, "
        f"s.current_epoch, s.n_epochs, s.limits_source, "
        f"(s.state IS DISTINCT FROM 'current' OR s.runs_fingerprint IS DISTINCT FROM coalesce(r.runs_fingerprint, '')) "
        f"AS stale, (s.runs_fingerprint IS DISTINCT FROM coalesce(r.runs_fingerprint, '')) AS runs_changed, "
        f"CASE WHEN s.state IS NULL THEN 'never refreshed' "
        f"WHEN s.state = 'refreshing' THEN 'a refresh began at ' || CAST(s.started_at AS VARCHAR) || ' by ' || "
        f"coalesce(s.owner, '?') || ' and has not finished' "
        f"WHEN s.state = 'failed' THEN 'the last refresh failed: ' || coalesce(s.reason, '?') "
        f"WHEN s.runs_fingerprint IS DISTINCT FROM coalesce(r.runs_fingerprint, '') THEN "
        f"'runs were stored, replaced or removed since the last refresh (' || CAST(s.n_runs AS VARCHAR) || "
        f"' covered, ' || CAST(coalesce(r.n_runs, 0) AS VARCHAR) || ' stored)' END AS stale_reason "
        f"FROM fleet_state s FULL OUTER JOIN ({RUNS_FINGERPRINT_SQL}) r ON s.launcher_id = r.launcher_id"),
}


def conform(name: str, table: pa.Table) -> pa.Table:
    """``table`` with fleet dataset ``name``'s columns, in order and type: columns the dataset gained
    since the file was written (``epoch``, the location columns, ...) are added empty, columns no longer
    in the schema are dropped, so a store written before still reads."""
    schema = FLEET_SCHEMAS[name]
    cols = [table[f.name] if f.name in table.column_names else pa.nulls(table.num_rows, f.type) for f in schema]
    return pa.table(cols, schema=pa.schema([pa.field(f.name, c.type) for f, c in zip(schema, cols)])).cast(schema)

