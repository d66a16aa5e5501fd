"""A comparable epoch's measured evidence as a fold over its runs in inspection order: each run's
place in the common grid, events, extreme cells and findings against its predecessor, and (for the
current epoch) the wear-rate map's running sums. ``pipelines.fleet.compute_launcher`` calls
:func:`fold_epoch` once per epoch, with what the last refresh carried (pipelines/fleet_carry.py).

**Incremental = full, by construction.** A full refresh folds every run from nothing; an incremental
one starts from the carry and folds only the runs after it. Both run the same code on the same
inputs in the same order (the per-run results are stored exactly: JSON floats and ``.npy`` arrays
round-trip bit for bit), so their outputs are the same bits: ``tests/test_incremental_refresh.py``
compares every fleet dataset after each of N runs.

What an epoch reads, given a carry of its first ``n`` runs: nothing for those runs, then each new
run's deviation (one read) and, for the first new run, its predecessor's (to compare the two); the
current epoch's latest run once more when no run is new (its map needs the latest grid). The carry
does not fit, and the epoch is folded from its first run, when its runs before the new ones are not
exactly the carried ones (a run replaced, removed or inserted earlier in the order), or its grid step
changed (the median trolley step of its runs). The wear-rate sums are rebuilt from the runs since
the last maintenance when that maintenance is not the carried one, or the epoch was not current.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from analytics.events import Event
from analytics.zgrid import RateSums
from storage.fleet import FLEET_SCHEMAS

from . import fleet_quality
from .fleet_carry import EpochCarry, RunSummary
from .locate import place_findings

__all__ = ["EpochFold", "fold_epoch", "repeat", "rows_table"]


def rows_table(name: str, rows) -> pa.Table:
    """Rows (a list of dicts, or a dict of columns) as fleet dataset ``name``."""
    schema = FLEET_SCHEMAS[name]
    if isinstance(rows, dict):
        if not rows:
            return schema.empty_table()
        return pa.table({f.name: rows[f.name].cast(f.type) if isinstance(rows[f.name], pa.Array)
                         else pa.array(rows[f.name], f.type, from_pandas=True) for f in schema}, schema=schema)
    return pa.Table.from_pylist([{f.name: r.get(f.name) for f in schema} for r in rows], schema=schema)


@dataclass
class EpochFold:
    """What :func:`fold_epoch` gives: the epoch's findings (located, in order), its tracked events and
    their (unlocated) alerts, the wear-rate map rows (current epoch), its carry, how many runs' cells
    it read and how many runs it took from the carry."""
    findings: pa.Table
    events: list
    event_alerts: list
    map_rows: dict
    carry: EpochCarry
    runs_read: int
    runs_carried: int


def fold_epoch(store, launcher_id: str, epoch: str, runs: list[RunSummary], shots: np.ndarray, start: int,
               step: float, config, carry: EpochCarry | None, prior_findings: pa.Table | None, current: bool,
               poses: Callable[[str], tuple[np.ndarray, np.ndarray]]) -> EpochFold:
    """Fold one epoch's ``runs`` (inspection order, shot counts ``shots``, trends from ``start``, grid
    step ``step``) from ``carry`` (None: from the first run). ``prior_findings``: the launcher's stored
    findings (those of this epoch are kept when the carry fits); ``poses(run_id)``: a run's frames
    and their z (for locating findings)."""
    n = len(runs)
    ids = [r.run_id for r in runs]
    fits = (carry is not None and carry.step_mm == step and len(carry.run_ids) <= n
            and carry.run_ids == ids[:len(carry.run_ids)]
            and all(r.events is not None and r.grid_step_mm == step for r in runs[:len(carry.run_ids)]))
    n_old = len(carry.run_ids) if fits else 0
    reads = [0]

    def cells(i: int) -> fleet_quality.RunCells:
        reads[0] += 1
        return fleet_quality.run_cells(store, runs[i].run_id, step, config.change, with_extremes=True)

    sums = None
    if current and n:
        if fits and carry.sums is not None and carry.sums.n is not None and carry.start == start < n_old:
            sums = carry.sums
        else:  # from the runs since the last maintenance, in order (the carried ones read again)
            sums = RateSums(step, np.zeros(0), int(shots[start]))
            for j in range(start, n_old):
                sums.add(cells(j).zgrid, int(shots[j]))
    new_rows: list[dict] = []
    prev = last = None
    for i in range(n_old, n):
        c = cells(i)
        r = runs[i]
        r.grid_step_mm, r.span, r.regions, r.extremes = step, list(fleet_quality.run_span(c)), list(c.bins.regions), \
            c.extremes
        r.events = [asdict(e) for e in fleet_quality.run_event_list(c, step, config.events)]
        if i > 0:
            a = prev if prev is not None else cells(i - 1)
            rows = fleet_quality.pair_findings(launcher_id, runs[i - 1].as_run(), r.as_run(), a, c, config.change)
            if rows:
                frames, z = poses(r.run_id)
                new_rows += [dict(f, epoch=epoch) for f in place_findings(rows, frames, z)]
        if sums is not None and i >= start:
            sums.add(c.zgrid, int(shots[i]))
        prev = last = c
    kept = prior_findings.filter(pc.equal(prior_findings["epoch"], epoch)) \
        if fits and prior_findings is not None and prior_findings.num_rows else FLEET_SCHEMAS["findings"].empty_table()
    findings = pa.concat_tables([kept, rows_table("findings", new_rows)]).combine_chunks()
    events, event_alerts = fleet_quality.tracked_event_rows(
        launcher_id, [r.as_run() for r in runs], [[Event(**e) for e in r.events] for r in runs],
        [tuple(r.span) for r in runs], [r.regions for r in runs], config.events)
    map_rows = {}
    if sums is not None:
        last = last if last is not None else cells(n - 1)
        map_rows = _map_rows(launcher_id, sums, last, step, config.rate_map_min_runs)
    return EpochFold(findings, events, event_alerts, map_rows,
                     EpochCarry(list(runs[0].epoch_key) if runs else [], step, ids, start, sums), reads[0], n_old)


def _map_rows(launcher_id: str, sums: RateSums, latest: fleet_quality.RunCells, step: float, min_runs: int) -> dict:
    """The ``wear_rate_map`` rows: every cell some run since the maintenance has, with its rate and the
    latest run's value there."""
    rm = sums.rate_map(min_runs)
    kk, bb = np.nonzero(rm.n_runs > 0)
    k0 = int(round(rm.z_mm[0] / step))
    lat = latest.zgrid.window(k0, k0 + rm.z_mm.size)
    return {"launcher_id": repeat(launcher_id, kk.size), "z_mm": rm.z_mm[kk], "s_mm": rm.s_mm[bb],
            "region": pa.array(list(latest.bins.regions), pa.string()).take(pa.array(latest.bins.region[bb])),
            "rate_um_per_shot": rm.rate_um_per_shot[kk, bb], "n_runs": rm.n_runs[kk, bb].astype(np.int64),
            "latest_um": lat[kk, bb]}


def repeat(text: str, n: int) -> pa.Array:
    """``n`` times ``text`` as an Arrow string array (a Python list of 200,000 strings is slow)."""
    return pa.array([text], pa.string()).take(pa.array(np.zeros(n, np.int64)))
