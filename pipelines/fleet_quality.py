"""The launcher refresh's measured-evidence part (issue 12): each stored run's usable cells on the
common z grid, the change findings that rest on them (``analytics.findings``), and the events
followed through the runs with their own alerts (``analytics.events``). ``pipelines.fleet`` calls
these; the pure maths is in ``analytics/``."""
from __future__ import annotations

import json
import warnings
from dataclasses import asdict, dataclass

import numpy as np

from analytics.bins import ContourBins
from analytics.events import Event, EventConfig, TrackedEvent, run_events, track_events
from analytics.findings import ChangeConfig, FrameCells, cell_sigma_um, detect_changes
from analytics.profile import BoreProfile
from analytics.zgrid import ZGrid, resample_z

__all__ = ["RunCells", "run_cells", "finding_rows", "event_rows", "EVENT_ALERT_LEVEL"]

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


def run_cells(store, run_id: str, step_mm: float, change: ChangeConfig = ChangeConfig()) -> RunCells:
    """Read a stored run's deviation cells and put the usable ones (trusted, not events) on the grid."""
    try:
        table = store.read_run_table(run_id, "deviation", _COLUMNS)
    except Exception:  # a run stored before the cells carried their support: all trusted, no events
        table = store.read_run_table(run_id, "deviation", _COLUMNS[:5])
    # columns as arrays (a run has ~200,000 cells: Python lists of them cost a third of a second)
    dev = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    n = table.num_rows
    dev.setdefault("spread_um", np.zeros(n))
    dev.setdefault("trusted", np.ones(n, bool))
    dev.setdefault("event", np.zeros(n, bool))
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
    order = np.argsort(z, kind="stable")
    z, dense, dsig, dall, devt = z[order], dense[order], dsig[order], dall[order], devt[order]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        level = np.nanmedian(dense, axis=0)
    return RunCells(resample_z(z, dense, step_mm, bin_mm, bins.centres_mm, dsig), FrameCells(z, dense, dsig),
                    bins, z, dall, devt, np.nan_to_num(level))


def finding_rows(launcher_id: str, runs: list[dict], data: list[RunCells], change: ChangeConfig) -> list[dict]:
    """Findings between consecutive inspections, as rows of the ``findings`` dataset."""
    out = []
    for i in range(1, len(runs)):
        bins = data[i].bins
        regions = np.asarray(bins.regions, dtype=object)
        for f in detect_changes(data[i - 1].zgrid, data[i].zgrid, data[i].cells, bins, change):
            d = asdict(f)
            d["region"] = str(regions[d.pop("region_index")])
            out.append(dict(d, launcher_id=launcher_id, run_id=runs[i]["run_id"],
                            previous_run_id=runs[i - 1]["run_id"], shot_count=runs[i]["shot_count"],
                            previous_shot_count=runs[i - 1]["shot_count"], threshold_um=change.threshold_um))
    return out


def _event_message(launcher_id: str, region: str, t: TrackedEvent, runs: list[dict]) -> str:
    e, first = t.event, runs[t.first]
    what = "foreign body or deposit lump" if e.kind == "deposit" else "pit"
    text = (f"{launcher_id} {region.replace('_', ' ')}: {what} of {e.depth_um:+.0f} um over {e.area_mm2:.0f} mm^2 "
            f"at z {e.z_mm:.0f} mm, s {e.s_mm:.1f} mm, first seen in run {first['run_id']} "
            f"({first['shot_count']} shots)")
    if t.persists:
        return text + f", still there in run {runs[t.last]['run_id']}"
    return text + f", gone in run {runs[t.cleared_by]['run_id']}"


def event_rows(launcher_id: str, runs: list[dict], data: list[RunCells], step_mm: float,
               config: EventConfig = EventConfig()) -> tuple[list[dict], list[dict]]:
    """The launcher's events followed through its runs (rows of ``events``) and their alerts (rows of
    ``alerts``, kind ``event``: open while the event persists, cleared by the first run that covers
    its place without it)."""
    per_run: list[list[Event]] = [run_events(d.z_mm, d.deviation_um, d.event, d.level_um, d.bins, step_mm, config)
                                  for d in data]
    spans = [(float(np.nanmin(d.z_mm)), float(np.nanmax(d.z_mm))) if d.z_mm.size else (np.inf, -np.inf)
             for d in data]
    rows, alerts = [], []
    for t in track_events(per_run, spans):
        e, fe = t.event, t.first_event
        region = str(data[t.last].bins.regions[e.region_index])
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
