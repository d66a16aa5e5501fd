"""The report's trend and straightness plots, scaled for reading at a glance: the axes cover the
inspections and the levels that matter now (those reached and the next one), not a distant forecast
(named at the edge instead) or an event (a value beyond twice the limit, such as a foreign body's
-5,000 um against a -300 um limit, is drawn at the edge with its value); the latest shot count is
marked."""
from __future__ import annotations

import math

import numpy as np

from analytics.limits import LEVELS
from analytics.wear import fit_trend

from .html import LEVEL_COLOURS, no_forecast_reason, png, plt

__all__ = ["trend_plot", "straightness_plot", "levels_shown", "robust_range"]

#: Without levels: a point further than this many (scaled) MADs from the median is drawn at the edge.
OUTLIER_MADS = 6.0
#: With levels: a value beyond this many times the limit (a foreign body's -5,000 um against a
#: -300 um limit) is an event, not wear, and is drawn at the edge with its value.
EVENT_X_LIMIT = 2.0


def levels_shown(levels, level: str | None) -> list[tuple[str, float]]:
    """(name, threshold) of the levels reached and the next one (all three when nothing says which)."""
    if levels is None:
        return []
    pairs = list(zip(LEVELS, levels.as_array()))
    if level is None:
        return pairs
    k = 0 if level == "none" else LEVELS.index(level) + 1
    return pairs[:min(k + 1, len(pairs))]


def robust_range(y: np.ndarray, levels=None) -> np.ndarray:
    """Which values set the axis: with ``levels``, those within EVENT_X_LIMIT times the limit;
    without, those within OUTLIER_MADS MADs (at least 5 um) of the median."""
    y = np.asarray(y, float)
    ok = np.isfinite(y)
    if levels is not None:
        return ok & (np.abs(y) <= EVENT_X_LIMIT * abs(levels.limit))
    if ok.sum() < 3:
        return ok
    med = np.median(y[ok])
    mad = 1.4826 * np.median(np.abs(y[ok] - med))
    return ok & (np.abs(y - med) <= OUTLIER_MADS * max(mad, 5.0))


def trend_plot(x, y, trend: dict | None, plan: dict | None, levels, title: str, current_shots: float) -> str:
    """One metric against shot count: inspections, the fit since the last maintenance with its 90 %
    prediction band, the levels reached and the next one, the forecast to the next level (when it
    falls within the plot, else named at the edge) and the latest shot count."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    fig, ax = plt.subplots(figsize=(6.6, 3.4))
    start = (trend or {}).get("since_maintenance_shot_count") or 0
    keep = x >= start
    first = float(np.nanmin(x)) if x.size else 0.0
    span = max(current_shots - first, 1.0)
    x_hi = current_shots + 0.3 * span
    nf = plan.get("next_level_shot_count") if plan else None
    nxt = plan.get("next_level") if plan else None
    show_fc = nf is not None and math.isfinite(nf) and nf <= current_shots + span
    if show_fc:
        x_hi = max(x_hi, nf + 0.08 * span)
    inside = robust_range(y, levels)
    ax.plot(x[inside & keep], y[inside & keep], "o", color="#1f77b4", label="inspections", zorder=3)
    if (inside & ~keep).any():
        ax.plot(x[inside & ~keep], y[inside & ~keep], "o", color="0.7", label="before the last maintenance")
    rate = (trend or {}).get("rate_um_per_shot")
    if rate is not None and math.isfinite(rate) and keep.sum() >= 2:
        tr = fit_trend(x[keep], y[keep])
        xs = np.linspace(max(start, first), x_hi, 200)
        ax.plot(xs, tr.predict_um(xs), color="#1f77b4", lw=1, label=f"fit {tr.rate_um_per_shot:.3g} um/shot")
        lo, hi = tr.prediction_band_um(xs)
        if np.isfinite(lo).any():
            ax.fill_between(xs, lo, hi, color="#1f77b4", alpha=0.13, label="90 % prediction band")
    shown = levels_shown(levels, plan["level"] if plan else None)
    for name, v in shown:
        ax.axhline(v, color=LEVEL_COLOURS[name], lw=1.2, ls="--", label=f"{name} {v:,.0f} um")
    if show_fc:
        lo_, hi_ = plan["next_level_low_shot_count"], plan["next_level_high_shot_count"]
        lo_ = max(lo_, first) if math.isfinite(lo_) else first
        hi_ = min(hi_, x_hi) if math.isfinite(hi_) else x_hi
        thr = plan[f"{nxt}_um"]
        ax.errorbar([nf], [thr], xerr=[[nf - lo_], [hi_ - nf]], fmt="s", color="k", capsize=4,
                    label=f"{nxt} forecast {nf:,.0f} shots (90 %)", zorder=4)
    ax.axvline(current_shots, color="0.35", lw=1, ls=":", label=f"latest inspection {current_shots:,.0f} shots")
    ref = np.concatenate([y[inside], [v for _, v in shown]])
    lo_y, hi_y = (float(ref.min()), float(ref.max())) if ref.size else (0.0, 1.0)
    pad = 0.12 * (hi_y - lo_y) + 5.0
    ax.set_ylim(lo_y - pad, hi_y + pad)
    off = ~inside & np.isfinite(y)
    for below in (True, False):
        sel = off & ((y < lo_y) if below else (y > hi_y))
        if not sel.any():
            continue
        edge = lo_y - 0.6 * pad if below else hi_y + 0.6 * pad
        ax.plot(x[sel], np.full(sel.sum(), edge), "v" if below else "^", color="#c0392b", ms=8,
                label=f"{sel.sum()} inspection(s) off scale: {y[sel].min():,.0f} to {y[sel].max():,.0f} um (an event)")
    ax.set_xlim(min(first, start) - 0.03 * span, x_hi)
    if plan and not show_fc and nxt:
        text = f"{nxt} forecast {nf:,.0f} shots, off the plot →" if nf is not None and math.isfinite(nf) else \
            f"no forecast to {nxt}: {no_forecast_reason(plan.get('forecast_status'))}"
        ax.text(0.99, 0.98, text, transform=ax.transAxes, ha="right", va="top", fontsize=7, color="0.3",
                bbox=dict(facecolor="white", alpha=0.8, lw=0, pad=1))
    ax.set_xlabel("shot_count")
    ax.set_ylabel("um")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False)  # never on the data
    return png(fig, title)


def straightness_plot(curves, levels: dict, plan: dict) -> str:
    """Side and arch deviation along the bore for every inspection, the latest drawn heavy; the
    levels (+-) of ``max_abs_side_um`` / ``max_abs_arch_um`` that are reached and the next one."""
    fig, axes = plt.subplots(1, 2, figsize=(14, 3.9), sharex=True)
    cmap = plt.get_cmap("viridis")
    n = max(len(curves) - 1, 1)
    for i, (label, z, side, arch) in enumerate(curves):
        latest = i == len(curves) - 1
        style = dict(color="k", lw=2.2, zorder=5) if latest else dict(color=cmap(i / n), lw=0.8, alpha=0.75)
        axes[0].plot(z, side, label=f"{label} (latest)" if latest else label, **style)
        axes[1].plot(z, arch, label=f"{label} (latest)" if latest else label, **style)
    for ax, metric, name in zip(axes, ("max_abs_side_um", "max_abs_arch_um"),
                                ("side_um (towards +x)", "arch_um (towards +y)")):
        vals = np.concatenate([np.asarray(c[2 if metric.endswith("side_um") else 3], float) for c in curves])
        vals = vals[np.isfinite(vals)]
        p = plan.get(metric)
        shown = levels_shown(levels.get(metric), p["level"] if p else None)
        for lv, v in shown:
            for sign in (1, -1):
                ax.axhline(sign * v, color=LEVEL_COLOURS[lv], lw=1.2, ls="--", label=f"{lv} ±{v:,.0f} um"
                           if sign > 0 else None)
        z, last = np.asarray(curves[-1][1], float), np.asarray(curves[-1][2 if metric.endswith("side_um") else 3], float)
        if np.isfinite(last).any():
            i = int(np.nanargmax(np.abs(last)))
            # aligned towards the inside of the plot, so that a maximum near either end of the bore
            # keeps its label within the axes
            zs = z[np.isfinite(z)]
            where = (z[i] - zs.min()) / max(float(np.ptp(zs)), 1e-9) if zs.size else 0.5
            ha = "left" if where < 0.3 else "right" if where > 0.7 else "center"
            ax.annotate(f"latest max |{name.split('_')[0]}| {abs(last[i]):,.0f} um at z {z[i]:,.0f} mm", (z[i], last[i]),
                        xytext=(0, -14 if last[i] < 0 else 10), textcoords="offset points", ha=ha,
                        fontsize=8, bbox=dict(facecolor="white", alpha=0.8, lw=0, pad=1))
        top = max([float(np.abs(vals).max()) if vals.size else 1.0] + [v for _, v in shown])
        ax.set_ylim(-1.1 * top, 1.1 * top)
        ax.set_xlabel("z_mm")
        ax.set_ylabel(name)
        ax.axhline(0, color="k", lw=0.5)
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, ncol=2, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                   title="inspection: shot count (run)", title_fontsize=8)
    return png(fig, "straightness")
