"""What happened to every inspection run: the run catalog's rows as a planner reads them, one line a
run with its outcome, the checks that failed or warned, and the reason. Shown by the report
("Every inspection run"), the Dagster asset ``inspections`` (a Markdown table) and ``bore runs``
(column ``outcome``)."""
from __future__ import annotations

__all__ = ["outcome", "inspection_rows", "markdown_table", "COLUMNS"]

COLUMNS = ("run_id", "launcher_id", "shot_count", "status", "outcome", "checks", "reason", "source_path",
           "attempts", "finished_at")


def outcome(row: dict) -> str:
    """One phrase: ingested (with warnings), refused by a check, refused as bad input, failed
    unexpectedly, interrupted, or still waiting / processing."""
    status, reason = row.get("status"), row.get("reason") or ""
    checks = row.get("checks") or []
    if status == "ingested":
        warned = [c["name"] for c in checks if c.get("verdict") == "warn"]
        return f"ingested, warning: {', '.join(warned)}" if warned else "ingested"
    if status == "failed":
        if reason.startswith("check "):
            return f"refused by check {reason.split()[1]}"
        if reason.startswith("unexpected"):
            return "failed: unexpected error"
        if reason.startswith("interrupted"):
            return "interrupted"
        return "refused: bad input"
    return {"received": "waiting to be processed", "processing": "processing"}.get(status, str(status))


def _checks(row: dict) -> str:
    bad = [f"{c['name']} {c['verdict']}" for c in row.get("checks") or [] if c.get("verdict") != "pass"]
    return ", ".join(bad)


def inspection_rows(catalog, launcher_id: str | None = None) -> list[dict]:
    """Every run of the catalog (of one launcher), by launcher and shot count, with its outcome."""
    out = []
    for r in catalog.runs(launcher_id=launcher_id):
        out.append({"run_id": r["run_id"], "launcher_id": r["launcher_id"], "shot_count": r["shot_count"],
                    "status": r["status"], "outcome": outcome(r), "checks": _checks(r), "reason": r["reason"],
                    "source_path": r["source_path"], "attempts": r["attempts"], "finished_at": r["finished_at"]})
    return out


def _cell(v) -> str:
    if v is None:
        return ""
    if hasattr(v, "strftime"):
        return v.strftime("%Y-%m-%d %H:%M")
    return str(v).replace("|", "\\|").replace("\n", " ")


def markdown_table(rows: list[dict], limit: int = 200) -> str:
    """The rows as a Markdown table (the newest ``limit`` runs when there are more)."""
    cols = ("run_id", "launcher_id", "shot_count", "outcome", "checks", "reason", "attempts")
    shown = rows[-limit:]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_cell(r[c]) for c in cols) + " |" for r in shown]
    if len(rows) > len(shown):
        lines.append(f"\n({len(rows) - len(shown)} earlier runs not shown: `bore runs` lists them all)")
    return "\n".join(lines)
