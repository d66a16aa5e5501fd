"""Events apart from wear: local features far beyond their region's general level.

A foreign body, a deposit lump or a deep pit is not wear: fitted as wear it gave the demo's
``left_insulator min_um`` trend a rate of -8.3 um/shot, a 90 % band over the whole plot and a dark
square in the wear-rate map. So each run's cells are tested against the **general level** of their
contour bin along the bore: per bin, the median of blocks of ``window_frames`` frames (150 mm at the
trolley's 6 mm step), interpolated linearly between block centres, so that the slow wear changes
along the bore (breech to muzzle, ablation bands) are part of the level and a feature shorter than
half a block is not. A cell is an **event cell** when its residual from that level exceeds
``max(min_um, k_sigma x the region's robust residual sigma)``: 1 mm by default, far beyond what a
bore wears between maintenances (a 0.3 mm pit is a finding of change detection, not an event) and
far beyond the ~5-20 um residual sigma. Event cells form 8-connected areas over (frame, bin); an area
needs ``min_cells`` cells over ``min_frames`` frames (one frame's cells could be one bad frame). The
event cells are flagged in the grid (:attr:`DeviationGrid.event`): region summaries, the wear-rate
map and the change findings leave them out, so the event cannot drive a trend, its forecast or the
map; it is reported on its own (:func:`run_events`, :func:`track_events`).

**Runs of any length, and their ends.** The rule must not depend on how long the run is:

- *A level that is itself a feature.* On a short run (the door accepts 3 frames) a body can cover
  most of a block, and a bin seen only where the body is (the points the body lifts out of an
  occluded sector) has the body as its only data: its block median is the body. So each block's
  level is checked against its contour neighbours (the median of the block levels of the bins of
  the same region within ``contour_window_mm`` along the contour): a block level more than
  ``min_um`` from that is not a bore level (no bore wears 1 mm more than the bore 20 mm beside it)
  and is replaced by it. Real wear varies across a rail by a few hundred um at most, so on a normal
  run no level is replaced.
- *An area cut by the scan.* An area touching the run's first or last frame may go on beyond the
  scan: there it needs ``min_cells`` cells but one frame is enough.
- *An area cut by missing data.* Cells of one frame separated only by cells without a trusted
  measurement (an occluded sector of the ring, a half-covered bin at the body's edge) over at most
  ``bridge_mm`` of contour belong to one area, so one body is one event.

Pure: arrays in, frozen dataclasses out.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np

from .deviation import DeviationGrid
from .errors import ConfigError
from .quality import _nanmedian as _fast_nanmedian

__all__ = ["EventConfig", "Event", "TrackedEvent", "general_level", "flag_events", "run_events", "track_events"]


@dataclass(frozen=True)
class EventConfig:
    """Event detection settings (module docstring)."""

    min_um: float = 1000.0
    k_sigma: float = 10.0
    window_frames: int = 25
    min_cells: int = 3
    min_frames: int = 2
    contour_window_mm: float = 20.0
    bridge_mm: float = 8.0

    def __post_init__(self):
        if not self.min_um > 0 or not self.k_sigma > 0:
            raise ConfigError("expected positive min_um and k_sigma", field="events")
        if not self.contour_window_mm > 0 or not self.bridge_mm >= 0:
            raise ConfigError("expected a positive contour_window_mm and a bridge_mm >= 0", field="events")
        if self.window_frames < 3 or self.min_cells < 1 or self.min_frames < 1:
            raise ConfigError("expected window_frames >= 3, min_cells >= 1, min_frames >= 1", field="events")

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _nanmedian(a, axis):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _fast_nanmedian(a, axis)


def general_level(dense: np.ndarray, window_frames: int, bins=None, config: "EventConfig | None" = None) -> np.ndarray:
    """The general level (F, B) of a dense grid (F, B, frames in bore order): block medians of
    ``window_frames`` frames per bin, linear between block centres (a bin's overall median where a
    block has no data). With ``bins`` (:class:`~analytics.bins.ContourBins`) and ``config``, a block
    level more than ``config.min_um`` from its contour neighbours' is replaced by theirs (module
    docstring)."""
    f, b = dense.shape
    if f == 0:
        return dense.copy()
    nb = max(int(np.ceil(f / window_frames)), 1)
    edges = np.linspace(0, f, nb + 1).round().astype(int)
    blocks = np.stack([_nanmedian(dense[edges[i]:edges[i + 1]], 0) for i in range(nb)])  # (nb, B)
    overall = _nanmedian(dense, 0)
    blocks = np.where(np.isnan(blocks), overall[None, :], blocks)
    if bins is not None and config is not None:
        blocks = _contour_checked(blocks, bins, config)
    centres = 0.5 * (edges[:-1] + edges[1:] - 1)
    pos = np.arange(f, dtype=float)
    if nb == 1:
        return np.broadcast_to(blocks[0], (f, b)).copy()
    hi = np.clip(np.searchsorted(centres, pos, side="right"), 1, nb - 1)
    lo = hi - 1
    w = np.clip((pos - centres[lo]) / (centres[hi] - centres[lo]), 0.0, 1.0)[:, None]
    return (1 - w) * blocks[lo] + w * blocks[hi]


def _contour_neighbours(bins, window_mm: float) -> np.ndarray:
    """(B, W) indices of the bins of the same region within ``window_mm`` along the contour of each
    bin (itself included), -1 padded."""
    c = bins.centres_mm
    d = np.abs(c[:, None] - c[None, :])
    d = np.minimum(d, bins.perimeter_mm - d)
    near = (d <= window_mm) & (bins.region[:, None] == bins.region[None, :])
    width = int(near.sum(1).max())
    idx = np.full((c.size, width), -1, np.int64)
    rows, cols = np.nonzero(near)
    slot = np.arange(rows.size) - np.searchsorted(rows, rows)
    idx[rows, slot] = cols
    return idx


def _contour_checked(blocks: np.ndarray, bins, config: "EventConfig") -> np.ndarray:
    """``blocks`` (nb, B) with each level more than ``min_um`` from the median of its contour
    neighbours' levels replaced by that median (a block level that is a feature, not the bore)."""
    idx = _contour_neighbours(bins, config.contour_window_mm)
    near = np.where(idx[None] >= 0, blocks[:, np.maximum(idx, 0)], np.nan)  # (nb, B, W)
    ref = _nanmedian(near, 2)
    with np.errstate(invalid="ignore"):
        off = np.abs(blocks - ref) > config.min_um
    return np.where(off, ref, blocks)


def _bridged(mask: np.ndarray, measured: np.ndarray, max_gap: int) -> np.ndarray:
    """``mask`` (F, B) with, in each frame, the gaps of at most ``max_gap`` bins between two mask
    cells that hold no measurement (``measured`` False) filled in."""
    if max_gap <= 0 or not mask.any():
        return mask
    r, c = np.nonzero(mask)
    gap = np.diff(c) - 1
    pairs = np.flatnonzero((r[1:] == r[:-1]) & (gap >= 1) & (gap <= max_gap))
    if pairs.size == 0:
        return mask
    blocked = np.cumsum(measured & ~mask, axis=1)
    out = mask.copy()
    for i in pairs:
        row, a, b = r[i], c[i], c[i + 1]
        if blocked[row, b - 1] == blocked[row, a]:
            out[row, a + 1:b] = True
    return out


def _areas(mask: np.ndarray, config: EventConfig, measured: np.ndarray | None = None, bin_mm: float = 1.0):
    """Labels (F, B) of the 8-connected areas of ``mask`` (F, B) with enough cells and frames (an
    area touching the first or last frame: enough cells; module docstring), cells of one frame
    across a gap of at most ``config.bridge_mm`` without a measurement (``measured`` False) joined;
    0 elsewhere and on the gap cells."""
    if not mask.any():  # no candidate cell (a run without events): scipy.ndimage is not even loaded
        return np.zeros(mask.shape, dtype=np.int32)
    from scipy import ndimage

    joined = mask if measured is None else _bridged(mask, measured, int(np.floor(config.bridge_mm / bin_mm + 1e-9)))
    labels, n = ndimage.label(joined, structure=np.ones((3, 3), bool))
    last = mask.shape[0] - 1
    keep = np.zeros(n + 1, bool)
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        sub = (labels[sl] == lab) & mask[sl]
        at_end = sl[0].start == 0 or sl[0].stop - 1 == last
        frames = sub.any(axis=1).sum()
        keep[lab] = sub.sum() >= config.min_cells and (frames >= config.min_frames or (at_end and frames >= 1))
    return np.where(keep[labels] & mask, labels, 0)


def flag_events(grid: DeviationGrid, config: EventConfig = EventConfig()) -> DeviationGrid:
    """``grid`` with :attr:`DeviationGrid.event` set on its event cells (trusted cells only)."""
    use = grid.trusted
    dense = grid.dense(where=use)
    resid = dense - general_level(dense, config.window_frames, grid.bins, config)
    limit = np.full(grid.bins.n_bins, config.min_um)
    for i in range(len(grid.bins.regions)):
        cols = grid.bins.region == i
        r = resid[:, cols]
        r = r[np.isfinite(r)]
        if r.size:
            sigma = 1.4826 * np.median(np.abs(r - np.median(r)))
            limit[cols] = max(config.min_um, config.k_sigma * sigma)
    with np.errstate(invalid="ignore"):
        mask = np.abs(resid) > limit[None, :]
    labels = _areas(mask, config, np.isfinite(dense), grid.bins.bin_mm)
    event = use & (labels[grid.frame_pos, grid.bin] > 0)
    return replace(grid, event=event)


@dataclass(frozen=True)
class Event:
    """One event in one run. ``kind`` 'deposit' (material inside the contour: a foreign body, a
    deposit lump) or 'pit' (material lost); ``z_mm``, ``s_mm`` its centre (weighted by the depth of
    its cells), ranges over its cells; ``deviation_um`` the extreme measured cell, ``depth_um`` that
    cell less its bin's general level; ``area_mm2``; ``n_cells``, ``n_frames`` its support."""

    kind: str
    region_index: int
    z_mm: float
    s_mm: float
    z_min_mm: float
    z_max_mm: float
    s_min_mm: float
    s_max_mm: float
    deviation_um: float
    depth_um: float
    area_mm2: float
    n_cells: int
    n_frames: int


def run_events(z_mm: np.ndarray, deviation_um: np.ndarray, event: np.ndarray, level_um: np.ndarray, bins,
               step_mm: float, config: EventConfig = EventConfig()) -> list[Event]:
    """The events of one run from its dense grid: ``z_mm`` (F,) frame positions in bore order,
    ``deviation_um`` and ``event`` (F, B) the cells and their event flags, ``level_um`` (B,) each
    bin's general level (for the depth), ``bins`` its :class:`~analytics.bins.ContourBins`."""
    mask = event & np.isfinite(deviation_um)
    labels = _areas(mask, config, np.isfinite(deviation_um), bins.bin_mm)
    if not labels.any():
        return []
    from scipy import ndimage

    out = []
    width = bins.width_mm
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        rows, cols = np.nonzero(labels[sl] == lab)
        rows, cols = rows + sl[0].start, cols + sl[1].start
        v = deviation_um[rows, cols]
        d = v - level_um[cols]
        i = int(np.argmax(np.abs(d)))
        w = np.abs(d)
        z, s = z_mm[rows], bins.centres_mm[cols]
        out.append(Event("deposit" if d[i] < 0 else "pit", int(bins.region[cols[i]]),
                         float(np.sum(w * z) / w.sum()), float(np.sum(w * s) / w.sum()),
                         float(z.min() - 0.5 * step_mm), float(z.max() + 0.5 * step_mm),
                         float(bins.lo_mm[cols].min()), float(bins.hi_mm[cols].max()), float(v[i]), float(d[i]),
                         float(np.sum(width[cols]) * step_mm), int(rows.size), int(np.unique(rows).size)))
    out.sort(key=lambda e: -abs(e.depth_um))
    return out


@dataclass(frozen=True)
class TrackedEvent:
    """An event followed through a launcher's runs (indices into the runs given): ``first`` the run
    that first showed it, ``last`` the latest that showed it, ``seen`` how many did, ``persists``
    whether the latest run that covers its place shows it, ``cleared_by`` the first run after
    ``last`` that covers its place without it (None if none); ``event`` its latest sighting,
    ``first_event`` its first."""

    event: Event
    first_event: Event
    first: int
    last: int
    seen: int
    persists: bool
    cleared_by: int | None


def _same(a: Event, b: Event, margin_mm: float) -> bool:
    return (a.kind == b.kind and a.z_min_mm - margin_mm <= b.z_max_mm and b.z_min_mm - margin_mm <= a.z_max_mm
            and a.s_min_mm - margin_mm <= b.s_max_mm and b.s_min_mm - margin_mm <= a.s_max_mm)


def track_events(per_run: list[list[Event]], z_ranges: list[tuple[float, float]],
                 margin_mm: float = 5.0) -> list[TrackedEvent]:
    """Follow events through runs in inspection order: an event of a later run is the same feature
    as a tracked one when their kinds agree and their (z, s) boxes overlap within ``margin_mm``.
    ``z_ranges`` (one per run) is the span each run scanned (a run that did not reach an event's
    place says nothing about it)."""
    tracks: list[dict] = []
    for i, events in enumerate(per_run):
        for e in events:
            t = next((t for t in tracks if t["last"] != i and _same(t["event"], e, margin_mm)), None)
            if t is None:
                tracks.append({"event": e, "first_event": e, "first": i, "last": i, "seen": 1})
            else:
                t.update(event=e, last=i, seen=t["seen"] + 1)
    out = []
    for t in tracks:
        e = t["event"]
        covered = [j for j in range(t["last"] + 1, len(per_run))
                   if z_ranges[j][0] <= e.z_min_mm and e.z_max_mm <= z_ranges[j][1]]
        out.append(TrackedEvent(e, t["first_event"], t["first"], t["last"], t["seen"], not covered,
                                covered[0] if covered else None))
    return out
