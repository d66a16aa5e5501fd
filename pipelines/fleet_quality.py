"""The launcher refresh's measured-evidence part (issue 12): each stored run's usable cells on the
common z grid, the change findings that rest on them (``analytics.findings``), and the events
followed through the runs with their own alerts (``analytics.events``). ``pipelines.fleet_fold``
calls these one run (or one pair of consecutive runs) at a time; the pure maths is in ``analytics/``."""
from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass

import numpy as np

from analytics.bins import ContourBins
from analytics.events import Event, EventConfig, TrackedEvent, run_events, track_events
from analytics.findings import ChangeConfig, FrameCells, cell_sigma_um, detect_changes
from analytics.profile import BoreProfile
from analytics.uncertainty import change_u95_um
from analytics.zgrid import ZGrid, resample_z

__all__ = ["RunCells", "run_cells", "pair_findings", "finding_rows", "run_event_list", "run_span",
           "tracked_event_rows", "event_rows", "EVENT_ALERT_LEVEL"]

#: the level of an event's alert (a foreign body or a deep pit needs looking at before the next shot)
EVENT_ALERT_LEVEL = "warning"
_COLUMNS = ["frame", "z_mm", "bin", "deviation_um", "n_points", "spread_um", "trusted", "event"]


@dataclass(frozen=True)
class RunCells:
    """A stored run's cells: ``zgrid`` (usable cells on the common grid, with standard errors),
    ``cells`` (the usable measured cells per frame), ``bins``; for its events ``z_mm`` (F,),
    ``deviation_um`` and ``event`` (F, B) over all trusted cells, ``level_um`` (B,) each bin's median."""

    zgrid: ZGrid
    cells: FrameCells
    bins: ContourBins
    z_mm: np.ndarray
    deviation_um: np.ndarray
    event: np.ndarray
    level_um: np.ndarray
    #: per region, where its largest and smallest cell are: (frame, z_mm, s_mm) of each (``with_extremes``)
    extremes: dict | None = None
    #: each usable cell's 95 % uncertainty (F, B) in the order of ``z_mm`` (None: the run has none stored)
    u95_um: np.ndarray | None = None


def _extremes(table) -> dict:
    """Per region of a run's deviation table: (frame, z_mm, s_mm) of its largest and of its smallest
    measured cell (the first of equal ones), where the region's alerts point (pipelines/locate.py)."""
    region = table.column("region").combine_chunks().dictionary_encode()
    idx = region.indices.to_numpy(zero_copy_only=False)
    v = table.column("deviation_um").to_numpy().astype(float)
    frame, z, s = (table.column(c).to_numpy() for c in ("frame", "z_mm", "s_mm"))
    ok = np.isfinite(v) & ~np.isnan(idx.astype(float))
    out = {}
    for r, name in enumerate(region.dictionary.to_pylist()):
        rows = np.flatnonzero(ok & (idx == r))
        if rows.size:
            hi, lo = rows[np.argmax(v[rows])], rows[np.argmin(v[rows])]
            out[name] = [int(frame[hi]), float(z[hi]), float(s[hi]), int(frame[lo]), float(z[lo]), float(s[lo])]
    return out


def run_cells(store, run_id: str, step_mm: float, change: ChangeConfig = ChangeConfig(),
              with_extremes: bool = False) -> RunCells:
    """Read a stored run's deviation cells and put the usable ones (trusted, not events) on the grid
    (``with_extremes``: and where each region's extreme cells are)."""
    extra = ["s_mm", "region"] if with_extremes else []
    try:
        try:
            table = store.read_run_table(run_id, "deviation", _COLUMNS + ["u95_um"] + extra)
        except Exception:  # a run stored before the cells carried their uncertainty
            table = store.read_run_table(run_id, "deviation", _COLUMNS + extra)
        dev = {c: table.column(c).to_numpy() for c in _COLUMNS}
        if "u95_um" in table.column_names:
            dev["u95_um"] = table.column("u95_um").to_numpy(zero_copy_only=False)
    except Exception:  # a run stored before the cells carried their support: all trusted, no events
        table = store.read_run_table(run_id, "deviation", _COLUMNS[:5] + extra)
        dev = {c: table.column(c).to_numpy() for c in _COLUMNS[:5]}
        n = len(dev["frame"])
        dev.update(spread_um=np.zeros(n), trusted=np.ones(n, bool), event=np.zeros(n, bool))
    bin_mm = store.read_run_table(run_id, "runs", ["bin_mm"]).column(0)[0].as_py()
    profile = BoreProfile.from_dict(json.loads(store.read_run_bytes(run_id, "profile.json")))
    bins = ContourBins.for_profile(profile, bin_mm)
    frame = np.asarray(dev["frame"])
    frames, pos = np.unique(frame, return_inverse=True)
    z = np.full(frames.size, np.nan)
    z[pos] = np.asarray(dev["z_mm"])
    b = np.asarray(dev["bin"])
    value = np.asarray(dev["deviation_um"], float)
    trusted = np.asarray(dev["trusted"], bool)
    event = np.asarray(dev["event"], bool)
    sigma = cell_sigma_um(np.asarray(dev["spread_um"], float), np.asarray(dev["n_points"]), change.min_sigma_um)
    shape = (frames.size, bins.n_bins)
    dense, dsig, dall, devt = np.full(shape, np.nan), np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape, bool)
    use = trusted & ~event
    dense[pos[use], b[use]] = value[use]
    dsig[pos[use], b[use]] = sigma[use]
    dall[pos[trusted], b[trusted]] = value[trusted]
    devt[pos[trusted], b[trusted]] = event[trusted]
    du95 = None
    if "u95_um" in dev and np.isfinite(np.asarray(dev["u95_um"], float)).any():
        du95 = np.full(shape, np.nan)
        du95[pos[use], b[use]] = np.asarray(dev["u95_um"], float)[use]
    order = np.argsort(z, kind="stable")
    z, dense, dsig, dall, devt = z[order], dense[order], dsig[order], dall[order], devt[order]
    du95 = None if du95 is None else du95[order]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        level = np.nanmedian(dense, axis=0)
    return RunCells(resample_z(z, dense, step_mm, bin_mm, bins.centres_mm, dsig), FrameCells(z, dense, dsig),
                    bins, z, dall, devt, np.nan_to_num(level), _extremes(table) if with_extremes else None, du95)


def _cell_u95(d: RunCells, z_mm: float, col: int) -> float:
    """The 95 % uncertainty of run ``d``'s measured cell nearest ``z_mm`` in bin ``col`` (NaN if none)."""
    if d.u95_um is None or d.z_mm.size == 0:
        return float("nan")
    i = int(np.nanargmin(np.abs(d.z_mm - z_mm))) if np.isfinite(d.z_mm).any() else 0
    return float(d.u95_um[i, col])


def pair_findings(launcher_id: str, previous: dict, run: dict, a: RunCells, b: RunCells,
                  change: ChangeConfig) -> list[dict]:
    """Findings between two consecutive inspections ``previous`` and ``run`` (dicts with run_id and
    shot_count) from their cells ``a`` and ``b``, as rows of the ``findings`` dataset."""
    regions = np.asarray(b.bins.regions, dtype=object)
    out = []
    for f in detect_changes(a.zgrid, b.zgrid, b.cells, b.bins, change):
        d = asdict(f)
        d["region"] = str(regions[d.pop("region_index")])
        col = int(np.clip(np.searchsorted(b.bins.hi_mm, f.s_peak_mm), 0, b.bins.n_bins - 1))
        d["depth_u95_um"] = change_u95_um(_cell_u95(a, f.z_peak_mm, col), _cell_u95(b, f.z_peak_mm, col))
        d["significant"] = None if not np.isfinite(d["depth_u95_um"]) else bool(abs(f.depth_um) > d["depth_u95_um"])
        out.append(dict(d, launcher_id=launcher_id, run_id=run["run_id"], previous_run_id=previous["run_id"],
                        shot_count=run["shot_count"], previous_shot_count=previous["shot_count"],
                        threshold_um=change.threshold_um))
    return out


def finding_rows(launcher_id: str, runs: list[dict], data: list[RunCells], change: ChangeConfig) -> list[dict]:
    """Findings between consecutive inspections, as rows of the ``findings`` dataset."""
    return [row for i in range(1, len(runs))
            for row in pair_findings(launcher_id, runs[i - 1], runs[i], data[i - 1], data[i], change)]


def _event_message(launcher_id: str, region: str, t: TrackedEvent, runs: list[dict]) -> str:
    e, first = t.event, runs[t.first]
    what = "foreign body or deposit lump" if e.kind == "deposit" else "pit"
    text = (f"{launcher_id} {region.replace('_', ' ')}: {what} of {e.depth_um:+.0f} um over {e.area_mm2:.0f} mm^2 "
            f"at z {e.z_mm:.0f} mm, s {e.s_mm:.1f} mm, first seen in run {first['run_id']} "
            f"({first['shot_count']} shots)")
    if t.persists:
        return text + f", still there in run {runs[t.last]['run_id']}"
    return text + f", gone in run {runs[t.cleared_by]['run_id']}"


def run_span(d: RunCells) -> tuple[float, float]:
    """The span a run scanned (its first and last frame's z): where it can confirm or clear an event."""
    return (float(np.nanmin(d.z_mm)), float(np.nanmax(d.z_mm))) if d.z_mm.size else (np.inf, -np.inf)


def tracked_event_rows(launcher_id: str, runs: list[dict], per_run: list[list[Event]],
                       spans: list[tuple[float, float]], regions: list[list[str]],
                       config: EventConfig = EventConfig()) -> tuple[list[dict], list[dict]]:
    """The launcher's events followed through its runs (rows of ``events``) and their alerts (rows of
    ``alerts``, kind ``event``: open while the event persists, cleared by the first run that covers
    its place without it), from each run's own events (``analytics.events.run_events``), scanned
    span and contour regions."""
    rows, alerts = [], []
    for t in track_events(per_run, spans):
        e, fe = t.event, t.first_event
        region = str(regions[t.last][e.region_index])
        first, last = runs[t.first], runs[t.last]
        cleared = runs[t.cleared_by] if t.cleared_by is not None else None
        event_id = f"{first['run_id']}:z{fe.z_mm:.0f}:s{fe.s_mm:.0f}"
        rows.append({"launcher_id": launcher_id, "event_id": event_id, "kind": e.kind, "region": region,
                     **{k: getattr(e, k) for k in ("z_mm", "s_mm", "z_min_mm", "z_max_mm", "s_min_mm", "s_max_mm",
                                                   "area_mm2", "depth_um", "deviation_um", "n_cells", "n_frames")},
                     "first_run_id": first["run_id"], "first_shot_count": first["shot_count"],
                     "last_run_id": last["run_id"], "last_shot_count": last["shot_count"], "n_runs_seen": t.seen,
                     "persists": t.persists, "cleared_run_id": cleared["run_id"] if cleared else None,
                     "cleared_shot_count": cleared["shot_count"] if cleared else None})
        threshold = float(np.copysign(config.min_um, e.depth_um))
        alerts.append({"launcher_id": launcher_id, "region": region, "metric": f"event {event_id}", "kind": "event",
                       "level": EVENT_ALERT_LEVEL, "value": e.depth_um, "threshold": threshold,
                       "run_id": last["run_id"], "shot_count": last["shot_count"], "raised_run_id": first["run_id"],
                       "raised_shot_count": first["shot_count"], "max_level": EVENT_ALERT_LEVEL,
                       "status": "open" if t.persists else "cleared",
                       "cleared_run_id": cleared["run_id"] if cleared else None,
                       "cleared_shot_count": cleared["shot_count"] if cleared else None, "cleared_value": None,
                       "message": _event_message(launcher_id, region, t, runs)})
    return rows, alerts


def run_event_list(d: RunCells, step_mm: float, config: EventConfig = EventConfig()) -> list[Event]:
    """One run's events on its epoch's grid step (``analytics.events.run_events``)."""
    return run_events(d.z_mm, d.deviation_um, d.event, d.level_um, d.bins, step_mm, config)


def event_rows(launcher_id: str, runs: list[dict], data: list[RunCells], step_mm: float,
               config: EventConfig = EventConfig()) -> tuple[list[dict], list[dict]]:
    """:func:`tracked_event_rows` of runs whose cells are all at hand."""
    return tracked_event_rows(launcher_id, runs, [run_event_list(d, step_mm, config) for d in data],
                              [run_span(d) for d in data], [list(d.bins.regions) for d in data], config)
