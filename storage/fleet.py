"""Fleet-level datasets: results across runs, recomputed after each ingest for the launcher touched.

    STORE/fleet/wear_trends.parquet     one row per launcher, region and metric (view ``wear_trends``)
    STORE/fleet/alerts.parquet          one row per alert episode, open or cleared (view ``alerts``)
    STORE/fleet/findings.parquet        changes between consecutive inspections (view ``findings``)
    STORE/fleet/wear_rate_map.parquet   wear rate per (z, s) cell of the common grid (view ``wear_rate_map``)
    STORE/fleet/maintenance_plan.parquet  per region and metric with limits: forecast to each level,
                                        urgency, suggested next inspection (view ``maintenance_plan``)

Everything that points at a place in the bore carries the same :data:`LOCATION` columns (alerts,
findings; the events of issue 12 take them too): the run it was seen in, its frame, ``z_mm`` from
the breech datum, ``s_mm`` along the contour (null when it is the whole cross-section, e.g.
straightness) and the region.

Each file holds every launcher; ``BoreStore.write_fleet`` (storage/base.py) rewrites it whole with one
launcher's rows replaced (:func:`merge_launcher_rows`), atomically: temp file + rename under the
folder store's lock, one PUT on S3.
"""
from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc

F64, STR, I64 = pa.float64(), pa.string(), pa.int64()

#: Where something is: run, frame, z (mm from the breech datum), s (mm along the contour), region.
LOCATION: list[tuple[str, pa.DataType]] = [("run_id", STR), ("frame", I64), ("z_mm", F64), ("s_mm", F64),
                                           ("region", STR)]
_LOC_EXTRA = LOCATION[1:4]  # frame, z_mm, s_mm: run_id and region are already in alerts and findings

#: Per level of the plan: forecast shot count, its 90 % interval, the level's threshold.
_PLAN_LEVELS = [(f"{lv}_{c}", t) for lv in ("watch", "warning", "limit")
                for c, t in (("um", F64), ("shot_count", F64), ("low_shot_count", F64), ("high_shot_count", F64))]

FLEET_SCHEMAS: dict[str, pa.Schema] = {
    "wear_trends": pa.schema([
        ("launcher_id", STR), ("region", STR), ("metric", STR), ("rate_um_per_shot", F64), ("n_runs", I64),
        ("rate_low_um_per_shot", F64), ("rate_high_um_per_shot", F64), ("confidence", F64),
        ("intercept_um", F64), ("residual_sd_um", F64), ("p_value", F64), ("significant", pa.bool_()),
        ("first_shot_count", I64), ("last_shot_count", I64), ("latest_value_um", F64),
        ("limit_level", STR), ("threshold_um", F64), ("forecast_shot_count", F64),
        ("forecast_low_shot_count", F64), ("forecast_high_shot_count", F64), ("status", STR),
        ("since_maintenance_shot_count", I64),
    ]),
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
    ]),
    "wear_rate_map": pa.schema([
        ("launcher_id", STR), ("z_mm", F64), ("s_mm", F64), ("region", STR),
        ("rate_um_per_shot", F64), ("n_runs", I64), ("latest_um", F64),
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


def conform(name: str, table: pa.Table) -> pa.Table:
    """``table`` (a fleet file as written by any version) in dataset ``name``'s schema: columns it
    lacks (added since it was written) are null, columns no longer in the schema are dropped."""
    schema = FLEET_SCHEMAS[name]
    cols = [table[f.name] if f.name in table.column_names else pa.nulls(table.num_rows, f.type) for f in schema]
    return pa.table(cols, names=schema.names).cast(schema)


def merge_launcher_rows(name: str, old: pa.Table | None, launcher_id: str | None, table: pa.Table) -> pa.Table:
    """Fleet dataset ``name`` with ``launcher_id``'s rows of ``old`` replaced by ``table`` (just
    ``table`` when ``launcher_id`` is None or there is no ``old``), cast to the dataset's schema."""
    schema = FLEET_SCHEMAS[name]
    table = table.select(schema.names).cast(schema)
    if launcher_id is None or old is None:
        return table
    old = conform(name, old)
    return pa.concat_tables([old.filter(pc.not_equal(old["launcher_id"], launcher_id)), table])
