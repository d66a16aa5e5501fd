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

