"""Fleet-level datasets: results across runs, recomputed after each ingest for the launcher touched.

    STORE/fleet/wear_trends.parquet     one row per launcher, region and metric (view ``wear_trends``)
    STORE/fleet/alerts.parquet          one row per alert episode, open or cleared (view ``alerts``)
    STORE/fleet/findings.parquet        changes between consecutive inspections (view ``findings``)
    STORE/fleet/wear_rate_map.parquet   wear rate per (z, s) cell of the common grid (view ``wear_rate_map``)

Each file holds every launcher; :func:`replace_launcher_rows` rewrites it with one launcher's rows
replaced, atomically (temp file + rename), under the store's lock.
"""
from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from sensors.runformat import atomic_write_bytes

F64, STR, I64 = pa.float64(), pa.string(), pa.int64()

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
    ]),
    "findings": pa.schema([
        ("launcher_id", STR), ("run_id", STR), ("previous_run_id", STR), ("shot_count", I64),
        ("previous_shot_count", I64), ("kind", STR), ("region", STR),
        ("z_min_mm", F64), ("z_max_mm", F64), ("s_min_mm", F64), ("s_max_mm", F64),
        ("z_peak_mm", F64), ("s_peak_mm", F64), ("n_cells", I64), ("area_mm2", F64),
        ("depth_um", F64), ("volume_mm3", F64), ("threshold_um", F64),
    ]),
    "wear_rate_map": pa.schema([
        ("launcher_id", STR), ("z_mm", F64), ("s_mm", F64), ("region", STR),
        ("rate_um_per_shot", F64), ("n_runs", I64), ("latest_um", F64),
    ]),
}


def fleet_file(root, name: str):
    return root / "fleet" / f"{name}.parquet"


def fleet_view_sql(root) -> list[str]:
    """CREATE VIEW statements of the fleet datasets (empty typed views before the first refresh)."""
    out = []
    for name, schema in FLEET_SCHEMAS.items():
        path = fleet_file(root, name)
        src = path if path.exists() else root / "_schema" / f"fleet_{name}.parquet"
        cols = ", ".join(f'"{f.name}"' for f in schema)
        out.append(f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM read_parquet('{src}')")
    return out


def replace_launcher_rows(root, name: str, launcher_id: str | None, table: pa.Table) -> None:
    """Rewrite fleet dataset ``name`` with ``launcher_id``'s rows replaced by ``table`` (all rows when
    ``launcher_id`` is None). Caller holds the store lock."""
    schema = FLEET_SCHEMAS[name]
    table = table.select(schema.names).cast(schema)
    path = fleet_file(root, name)
    if launcher_id is not None and path.exists():
        old = pq.read_table(path).cast(schema)
        old = old.filter(pc.not_equal(old["launcher_id"], launcher_id))
        table = pa.concat_tables([old, table])
    buf = pa.BufferOutputStream()
    pq.write_table(table, buf, compression="zstd")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue().to_pybytes())
