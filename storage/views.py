"""The store's datasets and views as plain text, without pyarrow: each dataset's columns (name and
type), the SQL views computed over them, and the statements that create the views.

``bore query`` builds its views from this module alone (no pyarrow: a third of a second of its
start-up, issue 21); the Arrow schemas are made from it (:func:`arrow_schema`:
``storage.tables.SCHEMAS`` for the per-run datasets, ``storage.fleet.FLEET_SCHEMAS`` for the fleet
ones), so the columns are defined once. A type is one of :data:`TYPES`.
"""
from __future__ import annotations

import hashlib

__all__ = ["Columns", "DATASETS", "DATASET_COLUMNS", "FLEET_COLUMNS", "FLEET_DATASETS", "FLEET_VIEW_SQL", "KEYS",
           "LOCATION", "OPTIONAL_DATASETS", "RUN_VIEW_SQL", "RUNS_FINGERPRINT_SQL", "SCHEMA_DIGEST", "TYPES", "VIEW_COLUMNS", "VIEW_SQL",
           "arrow_schema", "view_statements"]

#: (column name, type) in order
Columns = list[tuple[str, str]]

#: The column types, as the Arrow types they stand for.
TYPES = ("string", "int64", "int32", "float64", "float32", "bool", "timestamp_utc")

# ---------------------------------------------------------------------------- per-run datasets
KEYS = [("run_id", "string"), ("launcher_id", "string"), ("shot_count", "int64")]

DATASET_COLUMNS: dict[str, Columns] = {
    "runs": KEYS + [
        ("started_at", "timestamp_utc"), ("n_frames", "int64"),
        ("profile_name", "string"), ("n_frames_total", "int64"), ("n_frames_skipped", "int64"),
        ("n_frames_registered", "int64"), ("n_points", "int64"), ("trolley_id", "string"),
        ("step_mm", "float64"), ("wheelbase_mm", "float64"), ("notes", "string"),
        ("rms_median_um", "float64"), ("coverage_median", "float64"), ("bin_mm", "float64"),
        ("config_hash", "string"), ("source_path", "string"), ("ingested_at", "timestamp_utc"),
        ("warnings", "string"),
        # registration quality (analytics.quality): noise and pose consistency, not wear
        ("noise_median_um", "float64"), ("pose_jump_p99_um", "float64"), ("n_glints", "int64"),
        ("n_event_cells", "int64"), ("n_untrusted_cells", "int64"),
    ],
    "poses": KEYS + [
        ("frame", "int32"), ("z_mm", "float64"), ("range_mm", "float64"),
        ("roll_rad", "float64"), ("tx_mm", "float64"), ("ty_mm", "float64"),
        ("rms_um", "float64"), ("iterations", "int32"), ("converged", "bool"),
        ("coarse_roll_rad", "float64"), ("coarse_tx_mm", "float64"), ("coarse_ty_mm", "float64"),
        ("coarse_ok", "bool"), ("n_points", "int32"), ("coverage", "float64"), ("status", "string"),
        ("noise_um", "float64"), ("pose_jump_um", "float64"), ("n_glints", "int32"),
        # the pose's 95 % uncertainty (analytics.registration_types; NULL when not stated): ty's
        # split bound is its systematic part (not separable from uneven rail wear)
        ("tx_u95_um", "float64"), ("ty_u95_um", "float64"), ("roll_u95_rad", "float64"),
        ("ty_split_bound_um", "float64"),
    ],
    "deviation": KEYS + [
        ("frame", "int32"), ("z_mm", "float64"), ("bin", "int32"), ("s_mm", "float64"),
        ("region", "string"), ("deviation_um", "float32"), ("n_points", "int32"),
        # support (analytics.deviation, analytics.events): the bin's segment, the points' spread,
        # whether the cell is trusted (one surface) and whether it is part of an event
        ("segment", "int32"), ("spread_um", "float32"), ("trusted", "bool"), ("event", "bool"),
        # the cell's 95 % uncertainty (analytics.uncertainty; NULL when no pose uncertainty is stated)
        ("u95_um", "float32"),
    ],
    "straightness": KEYS + [
        ("frame", "int32"), ("z_mm", "float64"), ("spot_x_mm", "float64"), ("spot_y_mm", "float64"),
        ("x_rp_mm", "float64"), ("y_rp_mm", "float64"), ("side_um", "float64"), ("arch_um", "float64"),
        ("side_u95_um", "float64"), ("arch_u95_um", "float64"),
    ],
    "region_summary": KEYS + [
        ("region", "string"), ("mean_um", "float64"), ("p01_um", "float64"), ("p99_um", "float64"),
        ("min_um", "float64"), ("max_um", "float64"), ("n_cells", "int64"),
        # mean_um's 95 % uncertainty, the systematic part (the split bound) that shifts every figure,
        # and the median cell's (that of the percentiles and extremes)
        ("mean_u95_um", "float64"), ("systematic_u95_um", "float64"), ("cell_u95_um", "float64"),
    ],
    # bore height (rail to rail, along y at the same x) and width (insulator to insulator, along x at
    # the same y) per frame and position (analytics/boresize.py): figures that do not need the pose
    "bore_size": KEYS + [
        ("frame", "int32"), ("z_mm", "float64"), ("measure", "string"), ("position", "int32"),
        ("position_mm", "float64"), ("s_mm", "float64"), ("s_opposite_mm", "float64"),
        ("size_mm", "float64"), ("design_mm", "float64"), ("size_dev_um", "float32"), ("n_points", "int32"),
        ("spread_um", "float32"), ("noise_um", "float32"), ("trusted", "bool"), ("event", "bool"),
    ],
    "size_summary": KEYS + [
        ("measure", "string"), ("mean_mm", "float64"), ("design_mm", "float64"), ("mean_dev_um", "float64"),
        ("p05_dev_um", "float64"), ("p50_dev_um", "float64"), ("p95_dev_um", "float64"),
        ("min_dev_um", "float64"), ("max_dev_um", "float64"), ("n_cells", "int64"),
        # where the largest and the smallest size_dev_um are (an alert's place)
        ("max_frame", "int32"), ("max_z_mm", "float64"), ("max_position_mm", "float64"), ("max_s_mm", "float64"),
        ("min_frame", "int32"), ("min_z_mm", "float64"), ("min_position_mm", "float64"), ("min_s_mm", "float64"),
    ],
}
DATASETS = tuple(DATASET_COLUMNS)

#: The runs stored before a dataset existed have no file of it (their views leave them out).
OPTIONAL_DATASETS = ("bore_size", "size_summary")

# ---------------------------------------------------------------------------- fleet datasets (storage/fleet.py)
F64, STR, I64, TS, BOOL = "float64", "string", "int64", "timestamp_utc", "bool"

_TRENDS = [
    ("launcher_id", STR), ("region", STR), ("metric", STR), ("rate_um_per_shot", F64), ("n_runs", I64),
    ("rate_low_um_per_shot", F64), ("rate_high_um_per_shot", F64), ("confidence", F64),
    ("intercept_um", F64), ("residual_sd_um", F64), ("p_value", F64), ("significant", BOOL),
    ("first_shot_count", I64), ("last_shot_count", I64), ("latest_value_um", F64),
    ("limit_level", STR), ("threshold_um", F64), ("forecast_shot_count", F64),
    ("forecast_low_shot_count", F64), ("forecast_high_shot_count", F64), ("status", STR),
    ("since_maintenance_shot_count", I64),
    # the comparable epoch (pipelines/epochs.py) the trend is of
    ("epoch", STR), ("profile_name", STR), ("bin_mm", F64), ("current_epoch", BOOL),
    # uncertainty (analytics.uncertainty, analytics.wear; NULL when the runs state none): the latest
    # value's 95 % uncertainty, its systematic part, and what that adds to each end of the rate's interval
    ("value_u95_um", F64), ("systematic_u95_um", F64), ("rate_systematic_um_per_shot", F64),
]

#: Where something is: run, frame, z (mm from the breech datum), s (mm along the contour), region.
LOCATION: Columns = [("run_id", STR), ("frame", I64), ("z_mm", F64), ("s_mm", F64), ("region", STR)]
_LOC_EXTRA = LOCATION[1:4]  # frame, z_mm, s_mm: run_id and region are already in alerts and findings

#: Per level of the plan: forecast shot count, its 90 % interval, the level's threshold.
_PLAN_LEVELS = [(f"{lv}_{c}", t) for lv in ("watch", "warning", "limit")
                for c, t in (("um", F64), ("shot_count", F64), ("low_shot_count", F64), ("high_shot_count", F64))]

FLEET_COLUMNS: dict[str, Columns] = {
    "wear_trends": _TRENDS,
    "alerts": [
        ("launcher_id", STR), ("run_id", STR), ("region", STR), ("metric", STR), ("level", STR),
        ("value", F64), ("threshold", F64), ("message", STR), ("kind", STR), ("status", STR),
        ("shot_count", I64), ("raised_run_id", STR), ("raised_shot_count", I64), ("max_level", STR),
        ("cleared_run_id", STR), ("cleared_shot_count", I64), ("cleared_value", F64), ("limits_source", STR),
        *_LOC_EXTRA,
        # the value's 95 % uncertainty (NULL when not stated; of percentiles and extremes its systematic part)
        ("value_u95_um", F64),
    ],
    "findings": [
        ("launcher_id", STR), ("run_id", STR), ("previous_run_id", STR), ("shot_count", I64),
        ("previous_shot_count", I64), ("kind", STR), ("region", STR),
        ("z_min_mm", F64), ("z_max_mm", F64), ("s_min_mm", F64), ("s_max_mm", F64),
        ("z_peak_mm", F64), ("s_peak_mm", F64), ("n_cells", I64), ("area_mm2", F64),
        ("depth_um", F64), ("volume_mm3", F64), ("threshold_um", F64),
        *_LOC_EXTRA,
        # support (analytics.findings): measured cells of the later run that confirm the change
        ("n_frames", I64), ("n_measured", I64), ("noise_um", F64), ("snr", F64), ("epoch", STR),
        # the depth's 95 % uncertainty (the two runs' cells'), and whether |depth| exceeds it (NULL: not stated)
        ("depth_u95_um", F64), ("significant", BOOL),
    ],
    "wear_rate_map": [
        ("launcher_id", STR), ("z_mm", F64), ("s_mm", F64), ("region", STR),
        ("rate_um_per_shot", F64), ("n_runs", I64), ("latest_um", F64), ("epoch", STR),
    ],
    "epochs": [
        ("launcher_id", STR), ("epoch", STR), ("current", BOOL), ("profile_name", STR),
        ("profile_sha256", STR), ("bin_mm", F64), ("step_mm", F64), ("n_runs", I64),
        ("first_run_id", STR), ("first_shot_count", I64), ("last_run_id", STR), ("last_shot_count", I64),
        ("since_maintenance_shot_count", I64),
    ],
    "epoch_trends": _TRENDS,
    "fleet_state": [
        ("launcher_id", STR), ("state", STR), ("started_at", TS), ("finished_at", TS), ("owner", STR),
        ("n_runs", I64), ("runs_fingerprint", STR), ("last_run_id", STR), ("current_epoch", STR),
        ("n_epochs", I64), ("limits_source", STR), ("reason", STR),
    ],
    "events": [
        ("launcher_id", STR), ("event_id", STR), ("kind", STR), ("region", STR),
        ("z_mm", F64), ("s_mm", F64), ("z_min_mm", F64), ("z_max_mm", F64), ("s_min_mm", F64), ("s_max_mm", F64),
        ("area_mm2", F64), ("depth_um", F64), ("deviation_um", F64), ("n_cells", I64), ("n_frames", I64),
        ("first_run_id", STR), ("first_shot_count", I64), ("last_run_id", STR), ("last_shot_count", I64),
        ("n_runs_seen", I64), ("persists", BOOL), ("cleared_run_id", STR), ("cleared_shot_count", I64),
    ],
    "maintenance_plan": [
        ("launcher_id", STR), ("urgency", I64), ("region", STR), ("metric", STR), ("run_id", STR),
        ("shot_count", I64), ("value_um", F64), ("level", STR), ("next_level", STR),
        ("rate_um_per_shot", F64), ("rate_low_um_per_shot", F64), ("rate_high_um_per_shot", F64),
        *_PLAN_LEVELS,
        ("next_level_shot_count", F64), ("next_level_low_shot_count", F64), ("next_level_high_shot_count", F64),
        ("forecast_status", STR), ("next_inspection_shot_count", F64), ("next_inspection_rule", STR),
        ("since_maintenance_shot_count", I64), ("n_runs", I64),
        ("value_u95_um", F64),
    ],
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

#: Views over the fleet datasets (created after them, :data:`VIEW_SQL`). ``fleet_status``:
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

FLEET_DATASETS = tuple(FLEET_COLUMNS)

def _size_view(measure: str, position: str) -> str:
    """``bore_height`` / ``bore_width``: the rows of ``bore_size`` of one measure, named by it."""
    return (f"SELECT run_id, launcher_id, shot_count, frame, z_mm, position_mm AS {position}, s_mm, s_opposite_mm, "
            f"size_mm AS {measure}_mm, design_mm AS design_{measure}_mm, size_dev_um AS {measure}_dev_um, "
            f"n_points, spread_um, noise_um, trusted, event FROM bore_size WHERE measure = '{measure}'")


#: Views over the per-run datasets: the bore's height and width under their own names.
RUN_VIEW_SQL: dict[str, str] = {"bore_height": _size_view("height", "x_mm"),
                                "bore_width": _size_view("width", "y_mm")}

#: Views computed in SQL over the datasets, created after them (name -> SELECT). ``wear_trends`` and
#: ``alerts`` are fleet datasets, filled by pipelines/fleet.py after each ingest.
VIEW_SQL: dict[str, str] = {**RUN_VIEW_SQL, **FLEET_VIEW_SQL}

#: One view per stored dataset, with exactly these columns: the per-run datasets, then the fleet ones.
VIEW_COLUMNS: dict[str, Columns] = {**DATASET_COLUMNS, **FLEET_COLUMNS}

#: A digest of every view's columns: the folder store rewrites its ``_schema/`` files when it changes.
SCHEMA_DIGEST = hashlib.sha256(repr(sorted(VIEW_COLUMNS.items())).encode()).hexdigest()[:16]


def view_statements(sources: dict[str, str]) -> list[str]:
    """The CREATE VIEW statements of every view, each dataset's view over ``sources[name]`` (the SQL
    it selects from: a ``read_parquet(...)`` call or a relation registered on the connection)."""
    out = []
    for name, columns in VIEW_COLUMNS.items():
        cols = ", ".join(f'"{c}"' for c, _ in columns)
        out.append(f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM {sources[name]}")
    out.extend(f"CREATE OR REPLACE VIEW {name} AS {sql}" for name, sql in VIEW_SQL.items())
    return out


def arrow_schema(columns: Columns):
    """The ``pyarrow.Schema`` of ``columns``."""
    import pyarrow as pa

    types = {"string": pa.string(), "int64": pa.int64(), "int32": pa.int32(), "float64": pa.float64(),
             "float32": pa.float32(), "bool": pa.bool_(), "timestamp_utc": pa.timestamp("us", tz="UTC")}
    return pa.schema([(name, types[kind]) for name, kind in columns])
