"""The report's maps over the unrolled bore (z along it, s along the contour): the latest deviation
with the alerts and findings marked, zoomed crops around each of them, the difference against the
previous inspection, the wear-rate map with its hot spots, and the cross-section of one frame
against the design profile.

**No data** is never drawn as a colour of the map: a cell without a value (occluded, filtered out,
untrusted; in the difference map: in either inspection; in the rate map: no rate) shows the hatched
grey of :data:`NO_DATA`, which a legend entry under each map names with its count, and the note under
the map names the contour bins of each region that no frame measured ("lower_rail: 4 of 52 bins not
measured in any frame"). White is 0 um (``RdBu_r``'s middle), never "nothing measured". The region
names stand outside the map, on its right (they never cover data), in every map.
"""
from __future__ import annotations

import numpy as np
from matplotlib.patches import Patch, Rectangle

from .html import esc, png, plt

__all__ = ["region_spans", "deviation_map", "crop", "difference_map", "rate_map_plot", "cross_section",
           "symmetric_limit", "no_data_counts", "NO_DATA"]

DEV_LABEL = "deviation_um (+ wear, - deposit)"
#: How a cell without a value is drawn: light grey, hatched (no colour of RdBu_r, PuOr_r or white).
NO_DATA = dict(facecolor="#c8c8c8", edgecolor="#7a7a7a", hatch="////", lw=0)


def region_spans(bins):
    """(s_start, s_end, region) of the contiguous region runs along the contour bins."""
    spans, start = [], 0
    reg = bins.region
    for i in range(1, reg.size + 1):
        if i == reg.size or reg[i] != reg[start]:
            spans.append((bins.centres_mm[start] - 0.5 * bins.bin_mm, bins.centres_mm[i - 1] + 0.5 * bins.bin_mm,
                          bins.regions[reg[start]]))
            start = i
    return spans


def symmetric_limit(values, pct: float = 99.5, floor: float = 1.0) -> float:
    fin = np.abs(np.asarray(values, float))
    fin = fin[np.isfinite(fin)]
    return max(float(np.percentile(fin, pct)), floor) if fin.size else floor


def _regions(ax, bins, label: bool = True, s_lo=None, s_hi=None):
    """Region boundaries as dashed lines and (``label``) the region names outside the map, on its right."""
    mids, names = [], []
    for s0, s1, name in region_spans(bins):
        if s_lo is not None and (s1 < s_lo or s0 > s_hi):
            continue
        if s_lo is None or s_lo <= s0 <= s_hi:  # a boundary outside a crop would stretch its axis
            ax.axhline(s0, color="k", lw=0.6, ls="--")
        mids.append(0.5 * (max(s0, s_lo if s_lo is not None else s0) + min(s1, s_hi if s_hi is not None else s1)))
        names.append(name)
    if label and names:
        side = ax.secondary_yaxis("right")
        side.set_yticks(mids, labels=names, fontsize=8)
        side.tick_params(length=0, pad=3)


def _image(ax, img_bs, z, step, s_extent, lim, cmap="RdBu_r"):
    """``img_bs`` (s, z) on ``cmap``; its NaN cells transparent over the hatched :data:`NO_DATA`."""
    extent = [z[0] - 0.5 * step, z[-1] + 0.5 * step, s_extent[0], s_extent[1]]
    ax.add_patch(Rectangle((extent[0], extent[2]), extent[1] - extent[0], extent[3] - extent[2], zorder=0,
                           **NO_DATA))
    return ax.imshow(img_bs, aspect="auto", origin="lower", cmap=cmap, vmin=-lim, vmax=lim, interpolation="nearest",
                     extent=extent, zorder=1)


def no_data_counts(img_bs, bins, s_idx=None) -> tuple[int, int, list[tuple[str, int, int]]]:
    """Cells without a value in ``img_bs`` (s, z), all cells, and per region (name, bins of the region
    with no value in any frame, bins of the region); ``s_idx``: the contour bin of each row (default:
    every bin in order)."""
    img = np.asarray(img_bs, float)
    s_idx = np.arange(img.shape[0]) if s_idx is None else np.asarray(s_idx)
    empty_row = ~np.isfinite(img).any(axis=1)
    per = []
    for k, name in enumerate(bins.regions):
        rows = bins.region[s_idx] == k
        if rows.any():
            per.append((name, int((empty_row & rows).sum()), int(rows.sum())))
    return int((~np.isfinite(img)).sum()), int(img.size), per


def _no_data_legend(ax, img_bs, what: str = "occluded, filtered or untrusted") -> None:
    """A legend entry under the map: the hatched grey of :data:`NO_DATA`, with its count of cells."""
    img = np.asarray(img_bs, float)
    n = int((~np.isfinite(img)).sum())
    label = f"no data ({what}): {n:,} of {img.size:,} cells" if n else "no data: none (every cell has a value)"
    ax.legend(handles=[Patch(label=label, **NO_DATA)], fontsize=8, frameon=False, loc="upper left",
              bbox_to_anchor=(0.0, -0.13))


def _no_data_note(img_bs, bins, s_idx=None, what: str = "not measured in any frame") -> str:
    """The HTML note under a map: per region, its bins without a value in any frame."""
    n, total, per = no_data_counts(img_bs, bins, s_idx)
    whole = [f"{name}: {k} of {m} bins {what}" for name, k, m in per if k]
    if not n:
        return "<p class='note'>No data: none; every cell of the map has a value.</p>"
    text = (f"No data (hatched grey): {n:,} of {total:,} cells ({100.0 * n / total:.1f} %)"
            + (f"; {'; '.join(whole)}" if whole else "; every contour bin measured in some frame") + ".")
    return f"<p class='note'>{esc(text)}</p>"


def deviation_map(grid, bins, findings, marks, title) -> str:
    """The latest deviation over (z, s); ``findings`` as green boxes (F1...), ``marks`` (label, z_mm,
    s_mm) of the located alerts as numbered circles."""
    d = grid.deviation_um.T
    lim = symmetric_limit(d)
    fig, ax = plt.subplots(figsize=(14, 4.6))
    z = grid.z_mm
    im = _image(ax, d, z, grid.step_mm, (0, bins.n_bins * bins.bin_mm), lim)
    _regions(ax, bins)
    for i, f in enumerate(findings, 1):
        ax.add_patch(Rectangle((f["z_min_mm"], f["s_min_mm"]), f["z_max_mm"] - f["z_min_mm"],
                               f["s_max_mm"] - f["s_min_mm"], fill=False, ec="lime", lw=1.5))
        ax.text(f["z_max_mm"], f["s_max_mm"], f"F{i}", color="darkgreen", fontsize=8, fontweight="bold")
    for label, zm, sm in marks:
        ax.plot([zm], [sm], "o", ms=11, mfc="none", mec="k", mew=1.5)
        ax.annotate(label, (zm, sm), xytext=(7, 7), textcoords="offset points", fontsize=9, fontweight="bold",
                    bbox=dict(facecolor="white", alpha=0.85, lw=0, pad=1))
    ax.set_xlabel("z_mm (from the breech datum)")
    ax.set_ylabel("s_mm (along the contour)")
    ax.set_title(title)
    _no_data_legend(ax, d)
    fig.colorbar(im, ax=ax, label=DEV_LABEL + f", colours clipped at ±{lim:.0f}", pad=0.1)
    return png(fig, "deviation map") + _no_data_note(d, bins)


def crop(grid, bins, z_mm: float, s_mm: float, title: str, half_z_mm: float = 80.0, half_s_mm: float = 15.0,
         box=None) -> str:
    """A zoomed window of ``grid`` around (z_mm, s_mm), its own colour scale, the spot ringed (and
    ``box`` = (z0, z1, s0, s1) drawn)."""
    z = grid.z_mm
    half_z = max(half_z_mm, 8 * grid.step_mm)
    kz = (z >= z_mm - half_z) & (z <= z_mm + half_z)
    s = bins.centres_mm
    ks = (s >= s_mm - half_s_mm) & (s <= s_mm + half_s_mm)
    fig, ax = plt.subplots(figsize=(4.6, 2.9))
    if kz.sum() < 2 or ks.sum() < 2:
        ax.text(0.5, 0.5, "outside the scan", ha="center", transform=ax.transAxes)
        return png(fig, "crop")
    sub = grid.deviation_um[np.ix_(kz, ks)].T
    lim = symmetric_limit(sub, 100.0)
    zs, ss = z[kz], s[ks]
    im = _image(ax, sub, zs, grid.step_mm, (ss[0] - 0.5 * bins.bin_mm, ss[-1] + 0.5 * bins.bin_mm), lim)
    ax.set_xlim(zs[0] - 0.5 * grid.step_mm, zs[-1] + 0.5 * grid.step_mm)
    _regions(ax, bins, label=False, s_lo=ss[0], s_hi=ss[-1])
    ax.set_ylim(ss[0] - 0.5 * bins.bin_mm, ss[-1] + 0.5 * bins.bin_mm)
    if box is not None:
        ax.add_patch(Rectangle((box[0], box[2]), box[1] - box[0], box[3] - box[2], fill=False, ec="lime", lw=1.5))
    ax.plot([z_mm], [s_mm], "o", ms=14, mfc="none", mec="k", mew=1.5)
    ax.set_xlabel("z_mm", fontsize=8)
    ax.set_ylabel("s_mm", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(title, fontsize=8)
    n = int((~np.isfinite(sub)).sum())
    if n:
        ax.legend(handles=[Patch(label=f"no data: {n} of {sub.size} cells", **NO_DATA)], fontsize=7, frameon=False,
                  loc="upper left", bbox_to_anchor=(0.0, -0.2))
    cb = fig.colorbar(im, ax=ax, pad=0.01)
    cb.set_label("deviation_um", fontsize=7)
    cb.ax.tick_params(labelsize=7)
    return png(fig, "crop", dpi=95)


def difference_map(latest, previous, bins, findings, title) -> str | None:
    """``latest - previous`` on the common grid over the z both cover; None when they do not overlap."""
    k0 = max(latest.k0, previous.k0)
    k1 = min(latest.k0 + latest.deviation_um.shape[0], previous.k0 + previous.deviation_um.shape[0])
    if k1 - k0 < 2:
        return None
    diff = (latest.window(k0, k1) - previous.window(k0, k1)).T
    lim = symmetric_limit(diff)
    z = (k0 + np.arange(k1 - k0)) * latest.step_mm
    fig, ax = plt.subplots(figsize=(14, 4.2))
    im = _image(ax, diff, z, latest.step_mm, (0, bins.n_bins * bins.bin_mm), lim, cmap="PuOr_r")
    _regions(ax, bins)
    for i, f in enumerate(findings, 1):
        ax.add_patch(Rectangle((f["z_min_mm"], f["s_min_mm"]), f["z_max_mm"] - f["z_min_mm"],
                               f["s_max_mm"] - f["s_min_mm"], fill=False, ec="lime", lw=1.5))
        ax.text(f["z_max_mm"], f["s_max_mm"], f"F{i}", color="darkgreen", fontsize=8, fontweight="bold")
    ax.set_xlabel("z_mm")
    ax.set_ylabel("s_mm")
    ax.set_title(title)
    _no_data_legend(ax, diff, "in either inspection")
    fig.colorbar(im, ax=ax, label=f"change_um (+ more wear, - new deposit), clipped at ±{lim:.0f}", pad=0.1)
    return png(fig, "difference map") + _no_data_note(diff, bins, what="without a change in any frame")


def rate_map_plot(rows, bins, spots) -> str | None:
    """The wear-rate map (rows of ``wear_rate_map``) with the hot spots boxed and numbered (H1...)."""
    r = [x for x in rows if x["rate_um_per_shot"] is not None and np.isfinite(x["rate_um_per_shot"])]
    if not r:
        return None
    z = np.array([x["z_mm"] for x in r])
    s = np.array([x["s_mm"] for x in r])
    v = np.array([x["rate_um_per_shot"] for x in r])
    zall = np.unique([x["z_mm"] for x in rows])
    step = float(np.median(np.diff(zall))) if zall.size > 1 else 1.0
    zu = zall[0] + step * np.arange(int(round((zall[-1] - zall[0]) / step)) + 1)   # every node, empty ones too
    zi = np.clip(np.round((z - zu[0]) / step).astype(int), 0, zu.size - 1)
    si = bins.index_of_s(s)
    img = np.full((bins.n_bins, zu.size), np.nan)
    img[si, zi] = v
    lim = symmetric_limit(v, floor=1e-4)
    fig, ax = plt.subplots(figsize=(14, 4.2))
    im = _image(ax, img, zu, step, (0, bins.n_bins * bins.bin_mm), lim)
    _regions(ax, bins)
    placed: list[tuple[float, float]] = []   # labels in axes fractions: a label never covers another
    z_span, s_span = zu[-1] - zu[0] + step, bins.n_bins * bins.bin_mm
    for i, h in enumerate(spots, 1):
        ax.add_patch(Rectangle((h.z_min_mm, h.s_min_mm), h.z_max_mm - h.z_min_mm, h.s_max_mm - h.s_min_mm,
                               fill=False, ec="k", lw=1.2))
        fx, fy = (h.z_max_mm - zu[0]) / z_span, h.s_max_mm / s_span
        x0 = fx
        while any(abs(fx - x) < 0.028 and abs(fy - y) < 0.06 for x, y in placed):
            fx += 0.028   # side by side along the bore, a leader line to the box
        placed.append((fx, fy))
        ax.annotate(f"H{i}", (h.z_max_mm, h.s_max_mm), xytext=(zu[0] + fx * z_span, h.s_max_mm), fontsize=8,
                    fontweight="bold", bbox=dict(facecolor="white", alpha=0.8, lw=0, pad=1),
                    arrowprops=dict(arrowstyle="-", lw=0.6) if fx > x0 else None)
    ax.set_xlabel("z_mm")
    ax.set_ylabel("s_mm")
    ax.set_title("Wear rate per cell since the last maintenance (least squares over the inspections); "
                 "boxes: hot spots H1...")
    _no_data_legend(ax, img, "too few inspections measured the cell for a rate")
    fig.colorbar(im, ax=ax, label="rate_um_per_shot", pad=0.1)
    return png(fig, "wear-rate map") + _no_data_note(img, bins, what="without a rate")


def cross_section(profile, bins, s_mm, dev_um, title: str) -> str:
    """One frame against the design profile: left the contour with the deviation drawn along the
    outward normal, exaggerated (scale printed; values beyond the frame's 99th percentile clipped),
    right the deviation along the contour with the regions."""
    s_mm = np.asarray(s_mm, float)
    dev = np.asarray(dev_um, float)
    ok = np.isfinite(dev)
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(14, 5.2), gridspec_kw={"width_ratios": [1, 1.5]})
    pts, _ = profile.sample(0.2)
    a0.plot(np.r_[pts[:, 0], pts[0, 0]], np.r_[pts[:, 1], pts[0, 1]], color="0.55", lw=1.2, label="design profile")
    clip = max(float(np.percentile(np.abs(dev[ok]), 99)), 10.0) if ok.any() else 10.0
    width = float(np.ptp(pts[:, 0])) if pts.size else 50.0
    scale = 0.15 * width / (clip * 1e-3)  # the clipped deviation drawn as 15 % of the bore's width
    p, n = profile.point_at(s_mm)
    shown = np.clip(dev, -clip, clip) * 1e-3 * scale
    q = p + n * np.where(ok, shown, np.nan)[:, None]
    a0.plot(q[:, 0], q[:, 1], color="#c0392b", lw=1.0, label=f"measured, deviation x{scale:,.0f}")
    hit = ok & (np.abs(dev) > clip)
    if hit.any():
        a0.plot(q[hit, 0], q[hit, 1], "k.", ms=3, label=f"beyond ±{clip:.0f} um (clipped)")
    for s0, s1, name in region_spans(bins):
        (px, py), nn = (v[0] for v in profile.point_at(np.array([0.5 * (s0 + s1)])))
        side = abs(nn[0]) > 0.5   # a side wall: its name upright along it, inside, off the contour
        a0.annotate(name, (px, py), xytext=(px - (5 if side else 9) * nn[0], py - 9 * nn[1]), fontsize=7,
                    ha="center", va="center", rotation=90 if side else 0, color="0.25")
    a0.set_aspect("equal")
    a0.set_xlabel("x_mm")
    a0.set_ylabel("y_mm")
    a0.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.12), frameon=False)
    a0.grid(alpha=0.3)
    a1.plot(s_mm, dev, color="#c0392b", lw=1)
    for s0, s1, name in region_spans(bins):
        a1.axvline(s0, color="k", lw=0.5, ls="--")
        a1.text(0.5 * (s0 + s1), 1.0, name, transform=a1.get_xaxis_transform(), ha="center", va="bottom", fontsize=7)
    a1.axhline(0, color="k", lw=0.5)
    if ok.any():
        lo, hi = float(np.nanmin(np.clip(dev, -clip, clip))), float(np.nanmax(np.clip(dev, -clip, clip)))
        pad = 0.1 * (hi - lo) + 5
        a1.set_ylim(lo - pad, hi + pad)
    a1.set_xlabel("s_mm (along the contour)")
    a1.set_ylabel(DEV_LABEL)
    a1.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return png(fig, "cross-section")
