"""``bore plan``: when to act (the ``maintenance_plan`` view); ``bore alerts`` and ``bore alerts ack``:
the alerts with where they are, and their acknowledgement in the catalog."""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import typer

from ._common import STORE_HELP, open_catalog, open_store, pick_launcher, require_writer
from ._help import BoreCommand, BoreGroup
from ._output import Fmt, fail, format_table, rows_table

TABLE_WIDTH = 120


def plan_table_rows(rows: list[dict]) -> list[dict]:
    """The plan as the table shows it (120 columns): region and metric in one cell, one cell per
    level's forecast with its 90 % interval, the suggested inspection."""
    from pipelines.plan import HORIZON_X, forecast_text, reached

    out = []
    for r in rows:
        horizon = HORIZON_X * max(r["shot_count"], 1)
        d = {"#": r["urgency"], "region metric": f"{r['region']} {r['metric']}", "value_um": r["value_um"],
             "level": r["level"]}
        for lv in ("watch", "warning", "limit"):
            d[f"to_{lv}"] = forecast_text(r[f"{lv}_shot_count"], r[f"{lv}_low_shot_count"],
                                          r[f"{lv}_high_shot_count"], reached(r, lv), horizon)
        d["inspect_by_shot_count"] = r["next_inspection_shot_count"]
        out.append(d)
    return out


def plan(
    launcher: Optional[str] = typer.Option(None, help="Launcher id (default: the store's only launcher)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    format: Fmt = typer.Option(Fmt.table, "--format", help="Output format (csv and json: every column of the "
                                                           "maintenance_plan view, full precision)."),
):
    """When to act: each region and metric's level, the forecast to each level and the next inspection.

    Rows most urgent first (a higher current level, then the earliest plausible shot count of the next
    level). A forecast is the shot count where the wear trend reaches the level, with its 90 %
    prediction interval in brackets; the suggested next inspection follows the rule in
    analytics/plan.py (the usual interval, sooner when a level may be reached before it)."""
    from pipelines.plan import HORIZON_X, launcher_plan, next_inspection_of

    st = open_store(store, create=False)
    launcher = pick_launcher(st, launcher)
    rows = launcher_plan(st, launcher)
    if format is not Fmt.table:
        sys.stdout.write(format_table(rows_table(rows) if rows else rows_table([{"launcher_id": None}]), format))
        return
    if not rows:
        fail(f"launcher {launcher}: no maintenance plan (no limits apply, or the store predates it: "
             "'bore refresh' computes it)", code=1)
    typer.echo(f"launcher {launcher} at {rows[0]['shot_count']:,} shots (latest inspection {rows[0]['run_id']}):")
    sys.stdout.write(format_table(rows_table(plan_table_rows(rows)), Fmt.table))
    nxt = next_inspection_of(rows)
    if nxt:
        typer.echo(f"next inspection: by {nxt[0]:,.0f} shots: {nxt[1]}")
    typer.echo("to_LEVEL: shot count where the wear trend reaches the level [90 % prediction interval];")
    typer.echo(f"'> N' beyond {HORIZON_X}x the latest shot count, '-' no forecast ('--format csv' says why)")


alerts_app = typer.Typer(cls=BoreGroup, invoke_without_command=True,
                         help="List the maintenance alerts with where they are, or acknowledge one.")


def _located(store, catalog_rows: list[dict]) -> list[dict]:
    """Catalog alerts with the location of their store alert (same launcher, region, metric, kind
    and raising run)."""
    store_rows = store.query("SELECT launcher_id, region, metric, kind, raised_run_id, run_id, frame, z_mm, s_mm "
                             "FROM alerts").to_pylist()
    where = {(r["launcher_id"], r["region"], r["metric"], r["kind"], r["raised_run_id"]): r for r in store_rows}
    out = []
    for a in catalog_rows:
        s = where.get((a["launcher_id"], a["region"], a["metric"], a["kind"], a["raised_run_id"]), {})
        ack = ""
        if a["acknowledged_at"]:
            ack = f"{a['acknowledged_by']}: {a.get('acknowledged_note') or ''}".rstrip(": ")
        out.append({"alert_id": a["alert_id"], "launcher_id": a["launcher_id"], "level": a["level"],
                    "region": a["region"], "metric": a["metric"], "value": a["value"], "shot_count": a["shot_count"],
                    "run_id": a["run_id"], "frame": s.get("frame"), "z_mm": s.get("z_mm"), "s_mm": s.get("s_mm"),
                    "status": "cleared" if a["cleared_at"] else "open", "acknowledged": ack,
                    "acknowledged_at": a["acknowledged_at"], "message": a["message"]})
    return out


@alerts_app.callback()
def alerts(
    ctx: typer.Context,
    launcher: Optional[str] = typer.Option(None, help="Only this launcher."),
    all_: bool = typer.Option(False, "--all", help="Cleared alerts too (default: open ones)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
    format: Fmt = typer.Option(Fmt.table, "--format", help="Output format (csv and json: the message and times too)."),
):
    """List the maintenance alerts: level, where (run, frame, z_mm, s_mm) and acknowledgement.

    'bore alerts ack ID --note TEXT' acknowledges one (recorded in the run catalog)."""
    if ctx.invoked_subcommand is not None:
        ctx.obj = {"store": store}
        return
    st = open_store(store, create=False)
    rows = _located(st, open_catalog(st, create=False).alerts(launcher_id=launcher, active_only=not all_))
    narrow = ["alert_id", "launcher_id", "level", "region", "metric", "value", "shot_count", "frame", "z_mm", "s_mm",
              "acknowledged"]
    cols = narrow + (["status"] if all_ else []) if format is Fmt.table else list(rows[0]) if rows else narrow
    table = rows_table([{c: r[c] for c in cols} for r in rows]) if rows else rows_table([{c: None for c in cols}])
    text = format_table(table, format, max_width=TABLE_WIDTH, shrink="acknowledged")
    if not rows and format is Fmt.table:
        text = f"no {'' if all_ else 'open '}alerts{f' for launcher {launcher}' if launcher else ''}\n"
    sys.stdout.write(text)
    if format is Fmt.table and "...\n" in text:
        typer.echo("(notes cut to fit 120 columns: --format csv shows them whole)")


@alerts_app.command("ack", cls=BoreCommand)
def ack(
    ctx: typer.Context,
    alert_id: int = typer.Argument(..., metavar="ID", help="The alert's id (column alert_id of 'bore alerts')."),
    note: str = typer.Option(..., "--note", help="What was decided, e.g. 'grinding booked at 1,900 shots'."),
    by: Optional[str] = typer.Option(None, "--by", help="Who acknowledges (default: the login name)."),
    store: Optional[Path] = typer.Option(None, help=STORE_HELP),
):
    """Acknowledge an alert with a note (recorded in the run catalog, shown by the report).

    Acknowledging again replaces the note; the alert stays open until an inspection clears it."""
    import getpass

    st_loc = store or (ctx.obj or {}).get("store")
    require_writer("bore alerts ack")
    if not note.strip():
        fail("--note: expected what was decided, got an empty note")
    who = by or getpass.getuser()
    row = open_catalog(st_loc, create=False).acknowledge(alert_id, who, note.strip())
    if row is None:
        fail(f"ID: no alert {alert_id} in the catalog ('bore alerts --all' lists them)")
    typer.echo(f"alert {alert_id} ({row['launcher_id']} {row['region']} {row['metric']}, {row['level']}) "
               f"acknowledged by {who}: {note.strip()}")


def register(app: typer.Typer) -> None:
    app.command(cls=BoreCommand)(plan)
    app.add_typer(alerts_app, name="alerts")
