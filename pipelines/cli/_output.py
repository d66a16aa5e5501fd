"""What the commands print: tables (aligned text, CSV or JSON), numbers, one-line errors, and the
lines of an ingest batch (``bore ingest``, ``bore acquire --ingest``)."""
from __future__ import annotations

import csv
import io
import json
import math
import sys
from enum import Enum

import typer


class Fmt(str, Enum):
    table = "table"
    csv = "csv"
    json = "json"


def fail(message: str, code: int = 2):
    """End the command with ``error: MESSAGE`` on stderr (one line, never a traceback)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def fmt_number(v) -> str:
    """A cell as text: floats with up to 4 decimals (tiny or huge ones in 4 significant digits)."""
    if v is None:
        return ""
    if isinstance(v, float):
        if v != v:
            return "NaN"
        if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e9):
            return f"{v:.4g}"
        text = f"{v:.4f}".rstrip("0")
        return text + "0" if text.endswith(".") else text
    return str(v)


def format_table(table, fmt: Fmt = Fmt.table) -> str:
    """An Arrow table as an aligned table with a row count, CSV with a header, or JSON records."""
    rows = table.to_pylist()
    cols = table.column_names
    out = io.StringIO()
    if fmt is Fmt.csv:
        w = csv.writer(out, lineterminator="\n")
        w.writerow(cols)
        for r in rows:
            w.writerow(["" if r[c] is None else r[c] for c in cols])
    elif fmt is Fmt.json:
        def clean(v):
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v.isoformat() if hasattr(v, "isoformat") else v
        json.dump([{c: clean(r[c]) for c in cols} for r in rows], out, indent=1)
        out.write("\n")
    else:
        cells = [[fmt_number(r[c]) for c in cols] for r in rows]
        numeric = [bool(rows) and all(isinstance(r[c], (int, float)) or r[c] is None for r in rows) for c in cols]
        widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(cols)]

        def line(values):
            return "  ".join(v.rjust(w) if num else v.ljust(w)
                             for v, w, num in zip(values, widths, numeric)).rstrip()
        out.write(line(cols) + "\n")
        out.write("  ".join("-" * w for w in widths) + "\n")
        for row in cells:
            out.write(line(row) + "\n")
        out.write(f"({len(rows)} row{'s' if len(rows) != 1 else ''})\n")
    return out.getvalue()


def print_table(table, fmt: Fmt = Fmt.table, out=None) -> None:
    (out or sys.stdout).write(format_table(table, fmt))


def rows_table(rows: list[dict]):
    """Dicts (the keys of all of them, in order) as an Arrow table."""
    import pyarrow as pa

    keys = list(dict.fromkeys(k for r in rows for k in r))
    return pa.table({k: [r.get(k) for r in rows] for k in keys})


def print_run(rep, i: int, n: int, debug: bool = False) -> None:
    """The lines of one ``RunReport`` of a batch: ingested (frames, skipped, rms, seconds) and its
    warnings, or ``FAILED <path>: <reason>`` on stderr (with the traceback of a bug when ``debug``);
    the path is left out when the reason already starts with it."""
    prefix = f"[{i}/{n}]"
    if not rep.ok:
        where = "" if str(rep.reason).startswith(str(rep.source)) else f"{rep.source}: "
        typer.echo(f"{prefix} FAILED {where}{rep.reason}", err=True)
        if debug and rep.traceback:
            typer.echo(rep.traceback.rstrip("\n"), err=True)
        return
    skipped = f", {rep.n_skipped} frame(s) skipped" if rep.n_skipped else ""
    typer.echo(f"{prefix} ingested {rep.run_id} (launcher {rep.launcher_id}, {rep.shot_count} shots): "
               f"{rep.n_frames} frames{skipped}, median rms_um {rep.rms_median_um:.2f}, {rep.seconds:.1f} s")
    for c in rep.checks:
        if c.verdict == "warn":
            typer.echo(f"{prefix}   warning: check {c.stage}.{c.name}: {c.description}")
    for w in rep.warnings:
        typer.echo(f"{prefix}   warning: {w}")


def print_refresh(refreshed: dict, failed: dict, limits_source) -> None:
    """One line per launcher refreshed (its trends, findings, alerts and comparable epochs), then one
    line on stderr per launcher whose refresh failed (the message names it)."""
    for lid, c in refreshed.items():
        epochs = f", {c['epochs']} comparable epochs (current: {c['current_epoch']})" if c.get("epochs", 1) > 1 else ""
        typer.echo(f"launcher {lid}: {c['trends']} trends, {c['findings']} finding(s), "
                   f"{c['open_alerts']} open alert(s) of {c['alerts']} (limits: {limits_source}){epochs}")
    for message in failed.values():
        typer.echo(f"FAILED {message}", err=True)


def print_batch_end(report, store_root) -> None:
    """After the runs of ``bore ingest``: one line per launcher refreshed (or failed), then the totals."""
    print_refresh(report.refreshed, report.refresh_failed, report.limits_source)
    failed = f", {len(report.refresh_failed)} launcher refresh(es) failed" if report.refresh_failed else ""
    typer.echo(f"{report.n_ingested} ingested, {report.n_failed} failed{failed}; store {store_root}")
