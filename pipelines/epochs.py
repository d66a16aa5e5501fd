"""Comparable epochs of a launcher's history: which runs may be differenced, mapped and trended together.

Two runs are **comparable** when their deviation grids have the same cells and their region
summaries measure the same thing: they share the **epoch key**

    (design profile geometry, contour bin width ``bin_mm``)

- the design profile geometry: the SHA-256 of the profile's segments as stored with the run
  (``profile.json`` in its folder, canonical JSON), so a profile of another shape or width starts a
  new epoch even under the same name, and a renamed but identical profile does not;
- ``bin_mm``: the contour bin width the deviation was gridded with (``runs.bin_mm``).

Not in the key, because every run is put on the launcher's common grid anyway: the trolley's step
(runs are resampled onto ``z = k * step_mm``) and the registration settings.

An epoch is every run of the launcher with its key, in inspection order (shot count, start time,
run id), whether or not they are consecutive. Its name (``epoch`` in the fleet datasets) is
``<its first run's profile name>/<first 8 hex digits of the geometry hash>/bin_mm=<bin width>``. The **current**
epoch is the latest run's.

What is computed per epoch (pipelines/fleet.py): maintenance detection, the trends (every epoch's in
``epoch_trends``, the current epoch's in ``wear_trends``, one row per launcher, region and metric as
the contract says), findings (between consecutive runs of one epoch) and rate alerts (the current
epoch's). The wear-rate map is the current epoch's. Level alerts use the whole history: a deviation
from each run's own design profile is an absolute measure.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np

__all__ = ["Epoch", "comparable_epochs", "epoch_rows", "group_epochs", "profile_sha256"]


def profile_sha256(profile_doc: dict) -> str:
    """SHA-256 of a ``bore-profile/1`` document's geometry (its segments, canonical JSON; the name
    and other keys left out)."""
    text = json.dumps(profile_doc.get("segments"), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class Epoch:
    """Comparable runs of one launcher: their positions ``index`` in the launcher's run list."""

    epoch: str
    profile_name: str
    profile_sha256: str
    bin_mm: float
    index: tuple[int, ...]
    current: bool

    def take(self, runs: list[dict], shots: np.ndarray, obs: dict) -> tuple[list[dict], np.ndarray, dict]:
        """This epoch's runs, shot counts and observations ((region, metric) -> values)."""
        ix = np.asarray(self.index, dtype=np.int64)
        return [runs[i] for i in self.index], shots[ix], {k: v[ix] for k, v in obs.items()}


def group_epochs(keys: list[tuple[str, float]], names: list[str]) -> list[Epoch]:
    """The epochs of runs in inspection order given each run's key (profile geometry SHA-256,
    ``bin_mm``) and profile name, in the order of their first run; the latest run's is ``current``."""
    groups: dict[tuple[str, float], list[int]] = {}
    first: dict[tuple[str, float], str] = {}
    for i, (key, name) in enumerate(zip(keys, names)):
        groups.setdefault(key, []).append(i)
        first.setdefault(key, str(name or "profile"))  # the name its first run gives it
    last = len(keys) - 1
    return [Epoch(f"{first[k]}/{k[0][:8]}/bin_mm={k[1]:g}", first[k], k[0], k[1], tuple(ix), last in ix)
            for k, ix in groups.items()]


def comparable_epochs(store, launcher_id: str, runs: list[dict]) -> list[Epoch]:
    """The epochs of ``runs`` (one launcher's, in inspection order), in the order of their first run;
    the latest run's is ``current``."""
    if not runs:
        return []
    meta = {r["run_id"]: r for r in store.query(
        "SELECT run_id, bin_mm, profile_name FROM runs WHERE launcher_id = ?", [launcher_id]).to_pylist()}
    keys, names = [], []
    for r in runs:
        m = meta.get(r["run_id"], {})
        keys.append((profile_sha256(json.loads(store.read_run_bytes(r["run_id"], "profile.json"))),
                     float(m.get("bin_mm") or 1.0)))
        names.append(m.get("profile_name"))
    return group_epochs(keys, names)


def epoch_rows(launcher_id: str, epochs: list[Epoch], runs: list[dict], steps_mm: dict[str, float],
               since: dict[str, int | None]) -> list[dict]:
    """The ``epochs`` fleet dataset's rows: one per epoch (``steps_mm``: each epoch's grid step,
    ``since``: the shot count its trends start at, after its latest maintenance)."""
    out = []
    for ep in epochs:
        first, last = runs[ep.index[0]], runs[ep.index[-1]]
        out.append({"launcher_id": launcher_id, "epoch": ep.epoch, "current": ep.current,
                    "profile_name": ep.profile_name, "profile_sha256": ep.profile_sha256, "bin_mm": ep.bin_mm,
                    "step_mm": steps_mm.get(ep.epoch), "n_runs": len(ep.index),
                    "first_run_id": first["run_id"], "first_shot_count": first["shot_count"],
                    "last_run_id": last["run_id"], "last_shot_count": last["shot_count"],
                    "since_maintenance_shot_count": since.get(ep.epoch)})
    return out
