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

    def __post_init__(self):
        if not self.min_um > 0 or not self.k_sigma > 0:
            raise ConfigError("expected positive min_um and k_sigma", field="events")
        if self.window_frames < 3 or self.min_cells < 1 or self.min_frames < 1:
            raise ConfigError("expected window_frames >= 3, min_cells >= 1, min_frames >= 1", field="events")

    def as_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _nanmedian(a, axis):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _fast_nanmedian(a, axis)


def general_level(dense: np.ndarray, window_frames: int) -> np.ndarray:
    """The general level (F, B) of a dense grid (F, B, frames in bore order): block medians of
    ``window_frames`` frames per bin, linear between block centres (a bin's overall median where a
    block has no data)."""
    f, b = dense.shape
    if f == 0:
        return dense.copy()
    nb = max(int(np.ceil(f / window_frames)), 1)
    edges = np.linspace(0, f, nb + 1).round().astype(int)
    blocks = np.stack([_nanmedian(dense[edges[i]:edges[i + 1]], 0) for i in range(nb)])  # (nb, B)
    overall = _nanmedian(dense, 0)
    blocks = np.where(np.isnan(blocks), overall[None, :], blocks)
    centres = 0.5 * (edges[:-1] + edges[1:] - 1)
    pos = np.arange(f, dtype=float)
    if nb == 1:
        return np.broadcast_to(blocks[0], (f, b)).copy()
    hi = np.clip(np.searchsorted(centres, pos, side="right"), 1, nb - 1)
    lo = hi - 1
    w = np.clip((pos - centres[lo]) / (centres[hi] - centres[lo]), 0.0, 1.0)[:, None]
    return (1 - w) * blocks[lo] + w * blocks[hi]


def _areas(mask: np.ndarray, config: EventConfig):
    """Labels of the 8-connected areas of ``mask`` (F, B) with enough cells and frames."""
    if not mask.any():  # no candidate cell (a run without events): scipy.ndimage is not even loaded
        return np.zeros(mask.shape, dtype=np.int32)
    from scipy import ndimage

    labels, n = ndimage.label(mask, structure=np.ones((3, 3), bool))
    keep = np.zeros(n + 1, bool)
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        sub = labels[sl] == lab
        keep[lab] = sub.sum() >= config.min_cells and sub.any(axis=1).sum() >= config.min_frames
    return np.where(keep[labels], labels, 0)


def flag_events(grid: DeviationGrid, config: EventConfig = EventConfig()) -> DeviationGrid:
    """``grid`` with :attr:`DeviationGrid.event` set on its event cells (trusted cells only)."""
    use = grid.trusted
    dense = grid.dense(where=use)
    resid = dense - general_level(dense, config.window_frames)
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
    labels = _areas(mask, config)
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
    labels = _areas(mask, config)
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
