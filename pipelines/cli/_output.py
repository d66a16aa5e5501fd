"""What the commands print: tables (aligned text, CSV or JSON), numbers, one-line errors, and the
lines of an ingest batch (``bore ingest``, ``bore acquire --ingest``)."""
from __future__ import annotations

import csv
import io
import json
import math
import sys
import time
from decimal import Decimal
from enum import Enum

import typer

from pipelines.precision import DECIMALS, column_decimals  # noqa: F401  (DECIMALS re-exported)


class Fmt(str, Enum):
    table = "table"
    csv = "csv"
    json = "json"


def fail(message: str, code: int = 2):
    """End the command with ``error: MESSAGE`` on stderr (one line, never a traceback)."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def fmt_number(v, name: str | None = None) -> str:
    """A cell as text: a float rounded to the precision of its column's unit (:data:`DECIMALS`:
    ``deviation_um`` 0.1 um, ``z_mm`` 1 um, ...), else to 4 significant digits; ``inf``, ``NaN``."""
    if v is None:
        return ""
    if isinstance(v, float):
        if v != v:
            return "NaN"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        dec = column_decimals(name)
        if dec is None:
            if v == 0:
                return "0"
            if abs(v) < 1e-4 or abs(v) >= 1e9:
                return f"{v:.3e}"
            dec = min(max(0, 3 - int(math.floor(math.log10(abs(v))))), 8)
            text = f"{v:.{dec}f}"
            return text.rstrip("0").rstrip(".") if "." in text else text
        text = f"{v:.{dec}f}"
        return text[1:] if text.startswith("-") and float(text) == 0 else text
    if hasattr(v, "strftime") and hasattr(v, "hour"):  # a timestamp: UTC to the second
        if getattr(v, "tzinfo", None) is not None:
            from datetime import timezone

            v = v.astimezone(timezone.utc)
        return v.strftime("%Y-%m-%d %H:%M:%S")
    return str(v)


def _clip(text: str, width: int) -> str:
    return text if len(text) <= width else text[:max(width - 3, 0)] + "..."


def format_table(table, fmt: Fmt = Fmt.table, max_width: int | None = None, shrink: str | None = None) -> str:
    """An Arrow table as an aligned table with a row count (numbers rounded to their column's
    precision), CSV with a header, or JSON records (both at full precision). With ``max_width``
    the text column ``shrink`` is cut (ending in ``...``) so that the table's lines fit."""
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
            if isinstance(v, Decimal):  # DECIMAL columns: numbers, as JSON has them
                v = float(v)
            if isinstance(v, float) and not math.isfinite(v):
                return None
            return v.isoformat() if hasattr(v, "isoformat") else v
        # default=str: a value JSON has no type for (a BLOB, a UUID) is written as its text, never a traceback
        json.dump([{c: clean(r[c]) for c in cols} for r in rows], out, indent=1, default=str)
        out.write("\n")
    else:
        cells = [[fmt_number(r[c], c) for c in cols] for r in rows]
        numeric = [bool(rows) and all(isinstance(r[c], (int, float)) or r[c] is None for r in rows) for c in cols]
        widths = [max([len(c)] + [len(row[i]) for row in cells]) for i, c in enumerate(cols)]
        if max_width and shrink in cols and sum(widths) + 2 * (len(cols) - 1) > max_width:
            k = cols.index(shrink)
            widths[k] = max(len(shrink), max_width - (sum(widths) - widths[k]) - 2 * (len(cols) - 1))
            for row in cells:
                row[k] = _clip(row[k], widths[k])

        def line(values):
            return "  ".join(v.rjust(w) if num else v.ljust(w)
                             for v, w, num in zip(values, widths, numeric)).rstrip()
        out.write(line(cols) + "\n")
        out.write("  ".join("-" * w for w in widths) + "\n")
        for row in cells:
            out.write(line(row) + "\n")
        out.write(f"({len(rows)} row{'s' if len(rows) != 1 else ''})\n")
    return out.getvalue()


def print_table(table, fmt: Fmt = Fmt.table, out=None, max_width: int | None = None, shrink: str | None = None) -> None:
    (out or sys.stdout).write(format_table(table, fmt, max_width, shrink))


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



class Stages:
    """Progress of a long command, one line per stage on stderr: ``LABEL: STAGE (at 3.2 s)``. For
    work over ~3 s (``bore report``, ``bore ingest``, ``bore bench ...``); stdout keeps the results."""

    def __init__(self, label: str):
        self.label = label
        self.t0 = time.perf_counter()

    def __call__(self, stage: str) -> None:
        typer.echo(f"{self.label}: {stage} (at {time.perf_counter() - self.t0:.1f} s)", err=True)


class Counter:
    """Progress of ``total`` steps on stderr without a flood: on a terminal one line redrawn in place,
    else a line at most every ``every_s`` seconds and one at the end (a 20-frame extraction that
    takes a second prints one line)."""

    def __init__(self, what: str, total: int, every_s: float = 2.0, stream=None):
        self.what, self.total, self.every_s = what, total, every_s
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = self.last = time.perf_counter()
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def __call__(self, done: int) -> None:
        now = time.perf_counter()
        end = done >= self.total
        if not end and now - self.last < (0.2 if self.tty else self.every_s):
            return
        self.last = now
        text = f"{self.what} {done}/{self.total} ({now - self.t0:.1f} s)"
        if self.tty:
            self.stream.write("\r" + text + ("\n" if end else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
