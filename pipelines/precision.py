"""The precision each number is shown with, by the unit at the end of its name: tables of the CLI
(``pipelines/cli/_output.py``), the report and the Dagster metadata round with these; CSV, JSON and
the store keep full precision."""
from __future__ import annotations

import math

__all__ = ["DECIMALS", "column_decimals", "rounded"]


#: Decimals shown in table output, by the unit at the end of a column's name (longest match first):
#: 0.1 um, 1 um in mm, 1 urad, 10 ms, ... ``None``: 4 significant digits. CSV and JSON keep full precision.
DECIMALS: tuple[tuple[str, int | None], ...] = (
    ("_um_per_shot", None), ("_per_shot", None), ("shot_count", 0), ("_mm2", 1), ("_mm3", 2), ("_um", 1),
    ("_mm", 3), ("_mrad", 3), ("_rad", 6), ("_px", 3), ("_mb", 1), ("_s", 2), ("_per_s", 1), ("_x", 1),
    ("p_value", None), ("icc", 3), ("ci_low", 3), ("ci_high", 3), ("coverage", 3), ("coverage_median", 3),
    ("value", 1), ("threshold", 1), ("fraction", 3),
)


def column_decimals(name: str | None) -> int | None:
    """The decimals a column shows in a table (None: 4 significant digits), from its unit suffix."""
    if not name:
        return None
    best = None
    for suffix, dec in DECIMALS:
        if name == suffix or name.endswith(suffix):
            if best is None or len(suffix) > len(best[0]):
                best = (suffix, dec)
    return best[1] if best else None


def rounded(name: str | None, value):
    """``value`` rounded to the precision of ``name``'s unit (:data:`DECIMALS`; 4 significant digits
    when it has none); anything but a finite float is returned as it is."""
    if not isinstance(value, float) or not math.isfinite(value):
        return value
    dec = column_decimals(name)
    if dec is None:
        if value == 0:
            return 0.0
        dec = min(max(0, 3 - int(math.floor(math.log10(abs(value))))), 12)
    return round(value, dec)
