"""Fleet refreshes that never stop each other, never race, and trends that are never shown as current
when stale.

**One launcher at a time** (:func:`refresh_one`), across processes and hosts:

1. the launcher's refresh lease is taken (``BoreStore.refresh_lease``: an ``flock`` in the folder
   store, a conditional object with an expiry on S3), waiting up to :data:`LEASE_WAIT_S` for another
   refresh of it; when one ran meanwhile and covers the runs stored now, there is nothing to do;
2. its ``fleet_state`` row becomes ``refreshing`` (owner ``host:pid:start``, start time);
3. inside ``store.snapshot()`` (one committed state) its fleet datasets are recomputed from what the
   last refresh carried and the runs stored since (``pipelines.fleet.compute_launcher``: incremental,
   equal to a refresh from scratch);
4. they are written in one commit with the state ``current`` and what they cover (the count and the
   fingerprint of the launcher's runs, ``storage.fleet.RUNS_FINGERPRINT_SQL``), on the condition that
   no other write of the launcher's results came in between (``expect``: the version computed from);
   if one did (a lease lost), the refresh is done again from the new state, up to :data:`RETRIES` times.

A failure writes the state ``failed`` with a one-line reason naming the launcher and raises
:class:`FleetRefreshError`; :func:`refresh_launchers` collects those, so one launcher's failure never
stops another's refresh, and the stored runs are never touched. A run stored while a refresh ran is
covered by the refresh its own ingest does after it (which waits for the lease).

**Stale** (view ``fleet_status``, :func:`fleet_status`): a launcher whose state is not ``current``
(a refresh that died half-way, failed, or is running) or whose runs changed since its refresh (an
ingest killed before its refresh, ``--no-refresh``). Who acts on it:

- *refresh first*: ``bore ingest`` (the launchers it touched and every launcher :func:`needs_refresh`
  names), ``bore refresh``, ``bore report`` (its launcher), the Dagster fleet job;
- *say so*: ``bore query`` over a fleet view prints one warning line on stderr per stale launcher
  (:func:`stale_note`), and the report shows a banner.

:func:`needs_refresh` leaves alone a refresh in progress in a live process, and a refresh that failed
on exactly the runs stored now (it would fail again; ``bore refresh`` retries it on demand).
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone

from typing import TYPE_CHECKING

from analytics.errors import BoreError, StoreError
from storage.lease import LeaseLost, LeaseTimeout, owner_alive, this_owner
from storage.manifest import FleetConflict
from storage.views import FLEET_DATASETS, RUNS_FINGERPRINT_SQL

if TYPE_CHECKING:  # the refresh's own libraries (pipelines.fleet: SciPy, pyarrow) are loaded by a refresh,
    import pyarrow as pa  # not by the staleness check of `bore query`

    from analytics.limits import MaintenanceLimits

    from .fleet import FleetConfig

__all__ = ["FleetRefresh", "FleetRefreshError", "covered_runs", "fleet_status", "needs_refresh", "refresh_launchers",
           "refresh_one", "stale_launchers", "stale_note"]

#: A refresh in progress whose owner this host cannot check is taken for dead after this long.
REFRESH_LEASE = timedelta(hours=1)
#: How many times a refresh is done again when another write of the launcher's results came first.
RETRIES = 3
#: How long a refresh waits for another refresh of the same launcher (s).
LEASE_WAIT_S = 900.0
#: The fleet datasets' views; a query naming one is told when some launcher is stale.
FLEET_VIEWS = FLEET_DATASETS


class FleetRefreshError(BoreError):
    """A launcher's fleet refresh failed (its stored runs are intact; its state says ``failed``)."""

    def __init__(self, launcher_id: str, reason: str):
        super().__init__(f"launcher {launcher_id}: fleet refresh failed: {reason}; its stored runs are intact "
                         f"and its trends are marked stale ('bore refresh --launcher {launcher_id}' retries)")
        self.launcher_id, self.reason = launcher_id, reason


@dataclass(frozen=True)
class FleetRefresh:
    """What a refresh of several launchers did: counts per launcher refreshed, and the one-line
    message of each that failed (:class:`FleetRefreshError`)."""

    refreshed: dict = field(default_factory=dict)
    failed: dict = field(default_factory=dict)


def _now() -> datetime:
    return datetime.now(timezone.utc)


def covered_runs(store, launcher_id: str) -> dict:
    """The launcher's stored runs now: {'n_runs', 'runs_fingerprint', 'last_run_id'}."""
    rows = store.rows(f"SELECT * FROM ({RUNS_FINGERPRINT_SQL}) WHERE launcher_id = ?", [launcher_id]).to_pylist()
    return rows[0] if rows else {"n_runs": 0, "runs_fingerprint": "", "last_run_id": None}


def _state(launcher_id: str, state: str, started_at: datetime, cover: dict | None = None, counts: dict | None = None,
           limits_source: str | None = None, reason: str | None = None) -> "pa.Table":
    import pyarrow as pa

    from storage.fleet import FLEET_SCHEMAS

    cover, counts = cover or {}, counts or {}
    row = {"launcher_id": launcher_id, "state": state, "started_at": started_at,
           "finished_at": None if state == "refreshing" else _now(), "owner": this_owner(),
           "n_runs": cover.get("n_runs"), "runs_fingerprint": cover.get("runs_fingerprint"),
           "last_run_id": cover.get("last_run_id"), "current_epoch": counts.get("current_epoch"),
           "n_epochs": counts.get("epochs"), "limits_source": limits_source, "reason": reason}
    return pa.Table.from_pylist([row], schema=FLEET_SCHEMAS["fleet_state"])


def _reason(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return text if isinstance(exc, BoreError) else f"unexpected {type(exc).__name__}: {text}"


def _done_meanwhile(store, launcher_id: str, limits: "MaintenanceLimits", config: "FleetConfig") -> dict | None:
    """The counts of a refresh another process finished while this one waited for the lease, when it
    covers exactly the launcher's runs stored now against the same limits (else None)."""
    from .fleet_carry import Carry, config_hash

    state = store.state()
    try:
        row = store.read_fleet(launcher_id, "fleet_state", state)
        carry = Carry.loads(store.read_fleet(launcher_id, "_refresh", state), config_hash(config))
    except (OSError, StoreError):  # replaced meanwhile: refresh
        return None
    if row is None or carry is None or not row.num_rows:
        return None
    row = row.to_pylist()[0]
    stored = {(rid, str(e.location)) for rid, e in state.runs.items() if e.launcher_id == launcher_id}
    if row["state"] != "current" or row["limits_source"] != limits.source or \
            stored != {(s.run_id, s.location) for s in carry.runs}:
        return None
    return dict(carry.counts)


def _carried(store, launcher_id: str) -> bytes | None:
    """What the launcher's last refresh carried (None: none, or gone: a refresh from scratch)."""
    try:
        return store.read_fleet(launcher_id, "_refresh")
    except (OSError, StoreError):
        return None


def compute_launcher(store, launcher_id: str, limits: "MaintenanceLimits", config: "FleetConfig", **kw):
    """``pipelines.fleet.compute_launcher``, imported when a refresh runs (it loads the refresh's
    libraries, which the staleness check of a query never needs)."""
    from .fleet import compute_launcher as compute

    return compute(store, launcher_id, limits, config, **kw)


def refresh_one(store, launcher_id: str, limits: "MaintenanceLimits", config: "FleetConfig | None" = None,
                wait_s: float = LEASE_WAIT_S) -> dict:
    """Recompute and store one launcher's fleet datasets with its refresh state (module docstring).
    Returns the counts of ``pipelines.fleet.compute_launcher`` (``config``: default ``FleetConfig()``);
    raises :class:`FleetRefreshError`."""
    from .fleet import FleetConfig

    config = config or FleetConfig()
    started = _now()
    cover: dict | None = None
    try:
        with store.refresh_lease(launcher_id, wait_s) as lease:
            if lease.waited_s > 0:
                done = _done_meanwhile(store, launcher_id, limits, config)
                if done is not None:
                    return done
            try:
                store.write_fleet({"fleet_state": _state(launcher_id, "refreshing", started)}, launcher_id)
                for attempt in range(RETRIES + 1):
                    with store.snapshot():
                        entry = store.fleet_entry(launcher_id)
                        tables, counts = compute_launcher(store, launcher_id, limits, config,
                                                          previous=_carried(store, launcher_id))
                    cover = {k: counts[k] for k in ("n_runs", "runs_fingerprint", "last_run_id")}
                    tables["fleet_state"] = _state(launcher_id, "current", started, cover, counts, limits.source)
                    lease.check()
                    try:  # the state row last (dicts keep their order); one commit, if nobody wrote between
                        store.write_fleet(tables, launcher_id, expect=entry.version if entry else "")
                        return counts
                    except FleetConflict:  # another write of its results came first: again, from it
                        if attempt == RETRIES:
                            raise
            except LeaseLost:
                raise
            except Exception as exc:
                reason = _reason(exc)
                try:
                    if cover is None:  # what it failed on: the runs stored now (one query; failures only)
                        cover = covered_runs(store, launcher_id)
                    store.write_fleet({"fleet_state": _state(launcher_id, "failed", started, cover, None,
                                                             limits.source, reason)}, launcher_id)
                except Exception as exc2:  # the store cannot even take the state: say so too
                    reason += f" (and its refresh state could not be written: {_reason(exc2)})"
                raise FleetRefreshError(launcher_id, reason) from None
    except (LeaseTimeout, LeaseLost) as exc:  # another refresh of it is (or may be) running: left to it
        raise FleetRefreshError(launcher_id, str(exc)) from None


def refresh_launchers(store, launchers, limits: "MaintenanceLimits", config: "FleetConfig | None" = None) -> FleetRefresh:
    """:func:`refresh_one` of each launcher; a failure is collected, never stops the others."""
    done, failed = {}, {}
    for lid in dict.fromkeys(launchers):
        try:
            done[lid] = refresh_one(store, lid, limits, config)
        except FleetRefreshError as exc:
            failed[lid] = str(exc)
    return FleetRefresh(done, failed)


def fleet_status(store, launchers=None) -> list[dict]:
    """The rows of view ``fleet_status`` (of ``launchers``, default all), by launcher."""
    rows = store.rows("SELECT * FROM fleet_status ORDER BY launcher_id").to_pylist()
    wanted = None if launchers is None else set(launchers)
    return [r for r in rows if wanted is None or r["launcher_id"] in wanted]


def needs_refresh(row: dict, now: datetime | None = None) -> bool:
    """Whether a ``fleet_status`` row should be refreshed now: stale, and neither being refreshed by
    a live process (or one this host cannot check, for less than :data:`REFRESH_LEASE`) nor failed
    on exactly the runs stored now."""
    if not row["stale"]:
        return False
    if row["state"] == "refreshing":
        alive = owner_alive(row["owner"])
        started = row["started_at"]
        if alive or (alive is None and started is not None and (now or _now()) - started < REFRESH_LEASE):
            return False
    if row["state"] == "failed" and not row["runs_changed"]:
        return False
    return True


def stale_launchers(store, launchers=None) -> list[dict]:
    """The ``fleet_status`` rows of the stale launchers (of ``launchers``, default all)."""
    return [r for r in fleet_status(store, launchers) if r["stale"]]


def stale_note(store, sql: str) -> list[str]:
    """For a query naming a fleet view: one warning line per stale launcher, saying why (empty when
    the query names none, or every launcher is current)."""
    if not re.search(r"\b(" + "|".join(FLEET_VIEWS) + r")\b", sql, flags=re.IGNORECASE):
        return []
    return [f"warning: the fleet datasets of launcher {r['launcher_id']} are stale: {r['stale_reason']} "
            f"(bore refresh --launcher {r['launcher_id']})" for r in stale_launchers(store)]
