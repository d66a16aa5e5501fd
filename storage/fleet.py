"""Fleet-level datasets: results across runs, recomputed after each ingest for the launcher touched.

    STORE/fleet/wear_trends.parquet     one row per launcher, region and metric (view ``wear_trends``)
    STORE/fleet/alerts.parquet          one row per alert episode, open or cleared (view ``alerts``)
    STORE/fleet/findings.parquet        changes between consecutive inspections (view ``findings``)
    STORE/fleet/wear_rate_map.parquet   wear rate per (z, s) cell of the common grid (view ``wear_rate_map``)
    STORE/fleet/maintenance_plan.parquet  per region and metric with limits: forecast to each level,
                                        urgency, suggested next inspection (view ``maintenance_plan``)
    STORE/fleet/events.parquet          local features far beyond their region's level, followed
                                        through the runs (view ``events``)
    STORE/fleet/epochs.parquet          one row per launcher and comparable epoch (view ``epochs``)
    STORE/fleet/epoch_trends.parquet    the trends of every epoch (view ``epoch_trends``); ``wear_trends``
                                        holds the current epoch's
    STORE/fleet/fleet_state.parquet     one row per launcher: its last refresh, what it covered (view
                                        ``fleet_state``; view ``fleet_status`` says whether it is stale)

Comparable epochs (runs sharing design profile and contour bins) are pipelines/epochs.py's: trends,
findings and the wear-rate map carry the ``epoch`` they belong to.

Alerts and findings point at a place in the bore with the same :data:`LOCATION` columns: the run it
was seen in, its frame, ``z_mm`` from the breech datum, ``s_mm`` along the contour (null when it is
the whole cross-section, e.g. straightness) and the region; events carry ``z_mm``, ``s_mm`` and the
region too.

Each file holds every launcher; ``BoreStore.write_fleet`` (storage/base.py) rewrites it whole with one
launcher's rows replaced (:func:`merge_launcher_rows`), atomically: temp file + rename under the
folder store's lock, one PUT on S3.
"""
from __future__ import annotations

import pyarrow as pa
import pyarrow.compute as pc

from .views import FLEET_COLUMNS, FLEET_VIEW_SQL, LOCATION, RUNS_FINGERPRINT_SQL, arrow_schema  # noqa: F401,E402

#: The fleet datasets' Arrow schemas (their columns: ``storage.views.FLEET_COLUMNS``).
FLEET_SCHEMAS: dict[str, pa.Schema] = {name: arrow_schema(cols) for name, cols in FLEET_COLUMNS.items()}


def conform(name: str, table: pa.Table) -> pa.Table:
    """``table`` with fleet dataset ``name``'s columns, in order and type: columns the dataset gained
    since the file was written (``epoch``, the location columns, ...) are added empty, columns no longer
    in the schema are dropped, so a store written before still reads."""
    schema = FLEET_SCHEMAS[name]
    cols = [table[f.name] if f.name in table.column_names else pa.nulls(table.num_rows, f.type) for f in schema]
    return pa.table(cols, schema=pa.schema([pa.field(f.name, c.type) for f, c in zip(schema, cols)])).cast(schema)


def merge_launcher_rows(name: str, old: pa.Table | None, launcher_id: str | None, table: pa.Table) -> pa.Table:
    """Fleet dataset ``name`` with ``launcher_id``'s rows of ``old`` replaced by ``table`` (just
    ``table`` when ``launcher_id`` is None or there is no ``old``), cast to the dataset's schema."""
    table = conform(name, table)
    if launcher_id is None or old is None:
        return table
    old = conform(name, old)
    return pa.concat_tables([old.filter(pc.not_equal(old["launcher_id"], launcher_id)), table])
