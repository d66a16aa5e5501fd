"""``bore bench ingest``'s start-up figures (issue 21): how long a command takes before it does
anything, as ratios to a reference timed in the same run, alternating the two (medians).

- ``bore query --store S "SELECT count(*) AS n FROM runs"`` against a bare DuckDB process that opens
  the same store's views: ``python -c "import duckdb; duckdb.connect('S/bore.duckdb', read_only=True)
  .execute(SQL).fetchall()"`` (``S/bore.duckdb`` is the store's database for users who open DuckDB
  directly, storage/userdb.py: the same views over the same files). Target: at most 2x.
- ``bore --version`` and ``bore --help``: wall s (target 0.3 s) and their ratio to ``python -c pass``.

Each command runs in a fresh process (``pipelines.bench.ingest.measure``).
"""
from __future__ import annotations

import statistics
import sys
from pathlib import Path

from .ingest import bore_command, figure_row, measure

__all__ = ["REFERENCE_SQL", "duckdb_reference", "startup_figures"]

REFERENCE_SQL = "SELECT count(*) AS n FROM runs"


def duckdb_reference(store: Path, sql: str = REFERENCE_SQL) -> list[str]:
    """The bare DuckDB process ``bore query`` is compared with (module docstring)."""
    code = (f"import duckdb; con = duckdb.connect({str(Path(store) / 'bore.duckdb')!r}, read_only=True); "
            f"print(con.execute({sql!r}).fetchall())")
    return [sys.executable, "-c", code]


def alternate(a: list[str], b: list[str], n: int) -> tuple[float, float]:
    """Median wall s of ``a`` and of ``b``, run alternately ``n`` times each (after one untimed run
    of each, so both find their files in the page cache)."""
    measure(a)
    measure(b)
    ta, tb = [], []
    for _ in range(n):
        ta.append(measure(a)[0])
        tb.append(measure(b)[0])
    return statistics.median(ta), statistics.median(tb)


def startup_figures(store: Path, runs: int = 5, echo=None) -> list[dict]:
    """The start-up figures over the store ``store`` (one with runs and a ``bore.duckdb``): medians
    of ``runs`` alternating runs of each command and its reference (5 or more for a figure to quote)."""
    say = echo or (lambda _msg: None)
    n = max(1, runs)
    say(f"timing bore query against bare DuckDB (alternating, medians of {n})")
    bore_s, duck_s = alternate(bore_command("query", "--store", store, REFERENCE_SQL), duckdb_reference(store), n)
    say(f"timing bore --version and --help against python -c pass (alternating, medians of {n})")
    nothing = [sys.executable, "-c", "pass"]
    version_s, pass_s = alternate(bore_command("--version"), nothing, n)
    help_s, pass2_s = alternate(bore_command("--help"), nothing, n)
    return [figure_row(None, f"bore query '{REFERENCE_SQL}': wall_s (median of {n})", bore_s),
            figure_row(None, "bare DuckDB process, the same query over the store's bore.duckdb: wall_s", duck_s),
            figure_row("query_over_duckdb_x", "bore query / bare DuckDB (x)", bore_s / duck_s),
            figure_row("version_wall_s", f"bore --version: wall_s (median of {n})", version_s),
            figure_row(None, "bore --version / python -c pass (x)", version_s / pass_s),
            figure_row("help_wall_s", f"bore --help: wall_s (median of {n})", help_s),
            figure_row(None, "bore --help / python -c pass (x)", help_s / pass2_s)]
