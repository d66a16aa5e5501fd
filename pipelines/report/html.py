"""The report's HTML pieces: the style sheet, tables with unit-aware numbers, level badges, links,
and matplotlib figures embedded as base64 PNG (no external resources)."""
from __future__ import annotations

import base64
import html
import io
import math

import matplotlib

matplotlib.use("Agg")  # a headless report writer: never a window; set before pyplot is imported
import matplotlib.pyplot as plt  # noqa: E402

__all__ = ["CSS", "LEVEL_COLOURS", "badge", "esc", "fmt", "level_text", "no_forecast_reason", "png", "table", "plt"]

LEVEL_COLOURS = {"watch": "#b38f00", "warning": "#d35400", "limit": "#c0392b"}

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;max-width:1320px}
h1{margin-bottom:0} .sub{color:#555;margin-top:4px}
h2{border-bottom:2px solid #ddd;padding-bottom:4px;margin-top:32px}
h3{margin:18px 0 4px 0;font-size:15px}
table{border-collapse:collapse;margin:8px 0;font-size:13px}
th,td{border:1px solid #ddd;padding:4px 8px;text-align:left;vertical-align:top}
th{background:#f3f3f3} td.num{text-align:right;font-variant-numeric:tabular-nums;white-space:nowrap}
td.fc{white-space:nowrap;font-variant-numeric:tabular-nums}
.lvl{color:#fff;font-weight:bold;padding:2px 6px;border-radius:3px;text-transform:uppercase;font-size:12px;
     white-space:nowrap}
.lvl-none{color:#2a7d2a;font-weight:bold;font-size:12px}
.ok{color:#2a7d2a;font-weight:bold} .note{color:#555;font-size:13px;max-width:1150px}
.banner{background:#fff4e5;border:1px solid #e6b800;padding:8px 12px;margin:12px 0}
.next{background:#eef5ff;border:1px solid #7aa7e0;padding:8px 12px;margin:8px 0;font-size:15px}
.bad{color:#c0392b;font-weight:bold}
img{max-width:100%;border:1px solid #eee}
.crops{display:flex;flex-wrap:wrap;gap:10px} .crop{width:440px;font-size:12px}
.crop:target{outline:3px solid #7aa7e0}
.grid2{display:grid;grid-template-columns:1fr 1fr;gap:8px}
"""


def esc(v) -> str:
    return html.escape(str(v))


def fmt(v, nd: int = 1) -> str:
    """A cell's text: numbers with thousands separators at ``nd`` decimals, ``-`` for none."""
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        if math.isinf(v):
            return "open"
        return f"{v:,.{nd}f}"
    if isinstance(v, int):
        return f"{v:,}"
    if hasattr(v, "strftime"):
        return v.strftime("%Y-%m-%d %H:%M")
    return esc(v)


def level_text(level: str | None) -> str:
    """A level as words: ``none`` (and no level) is "within limits", as the badges say."""
    return "within limits" if level in (None, "none") else str(level)


def no_forecast_reason(status: str | None) -> str:
    """Why a level has no forecast, without the stored status's own "no forecast: " (so that "no
    forecast to watch: " + this reads once)."""
    text = str(status or "unknown")
    return text[len("no forecast: "):] if text.startswith("no forecast: ") else text


def badge(level: str | None) -> str:
    if level in LEVEL_COLOURS:
        return f'<span class="lvl" style="background:{LEVEL_COLOURS[level]}">{level}</span>'
    return '<span class="lvl-none">within limits</span>' if level in (None, "none") else esc(level)


def table(rows: list[dict], cols: list[tuple[str, str, int | None]], raw: tuple[str, ...] = ()) -> str:
    """cols: (key, header with unit, decimals, or None for text). Keys in ``raw`` hold HTML already;
    ``level`` keys become badges."""
    if not rows:
        return '<p class="note">none</p>'
    head = "".join(f"<th>{esc(h)}</th>" for _, h, _ in cols)
    body = []
    for r in rows:
        cells = []
        for k, _, nd in cols:
            v = r.get(k)
            if k in raw:
                cells.append(f"<td class='fc'>{v if v is not None else ''}</td>")
            elif k in ("level", "max_level"):
                cells.append(f"<td>{badge(v)}</td>")
            elif nd is None:
                cells.append(f"<td>{fmt(v)}</td>")
            else:
                cells.append(f'<td class="num">{fmt(float(v) if v is not None else None, nd)}</td>')
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def png(fig, alt: str = "plot", dpi: int = 90) -> str:
    """The figure as an embedded PNG ``<img>`` (the figure is closed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return f'<img alt="{esc(alt)}" src="data:image/png;base64,{base64.b64encode(buf.getvalue()).decode()}">'
