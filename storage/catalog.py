"""The run catalog: launchers, campaigns, inspection runs with their checks, and alerts (SQLAlchemy 2.x).

One row per inspection run says what happened to it. Its ``status`` is what the store holds:
``received`` (seen complete in the inbox), ``processing``, ``ingested``, ``failed`` with the reason,
or ``interrupted`` (the ingest died: killed, host lost); once a version is stored the run stays
``ingested`` whatever later attempts do. Its **latest attempt** is told apart
(``last_attempt_status``, ``last_attempt_reason``, ``last_attempt_started_at/finished_at``): a
refused re-ingest of a stored run is a failed attempt of an ``ingested`` run. With them: the
effective config hash, the timings and the verdicts of its checks (:meth:`Catalog.record_checks`).

**An attempt that died.** An attempt in progress is held by an *owner* (``host:pid:start`` of the
process, ``storage.lease``) and a *lease* (:data:`LEASE_S`, renewed by each of its catalog writes).
Opening the catalog (every ``bore`` command that uses it, the Dagster sensors and assets) marks
``interrupted`` each attempt whose owner process on this host is gone, or, for an owner this host
cannot check (another host's, a Dagster run's separate step processes), whose lease has expired.

**Concurrent writers** (two ingests of the same run at once) never fail: each write is one
transaction that is run again when it lost a race (``storage.catalog_db.write_transaction``).

Alerts are not evaluated here: the one alert engine is the limits file over each launcher's history
(pipelines/fleet.py), mirrored into the catalog by :meth:`Catalog.sync_alerts`, where they are
acknowledged.

The database is the ``url`` argument (a SQLAlchemy URL, e.g. ``postgresql+psycopg://user@host/bore``), else
SQLite in the store folder (``STORE/catalog.sqlite``); nothing here reads the environment. Tables in
``storage.catalog_models``; the Alembic migrations (``storage/migrations``) are applied on open.
"""
from __future__ import annotations

import os
from datetime import datetime, timedelta
from typing import Any, Iterable, Optional

from sqlalchemy import select, update
from sqlalchemy.exc import DBAPIError, SQLAlchemyError
from sqlalchemy.orm import Session

from analytics.errors import StoreError

from .catalog_db import (HEAD_REVISION, MIGRATIONS, check_revision, default_catalog_url, finite as _finite,
                         json_safe as _json_safe, make_engine, permission_error, refuse_write, upgrade, utc as _utc,
                         utcnow, write_transaction)
from .catalog_models import Alert, Base, Campaign, InspectionRun, Launcher
from .lease import owner_alive, this_owner

__all__ = ["ATTEMPT_STATUSES", "Base", "CHECK_VERDICTS", "Catalog", "HEAD_REVISION", "LEASE_S", "MIGRATIONS",
           "STATUSES", "default_catalog_url", "upgrade"]

STATUSES = ("received", "processing", "ingested", "failed", "interrupted")
ATTEMPT_STATUSES = ("processing", "ingested", "failed", "interrupted")
CHECK_VERDICTS = ("pass", "warn", "fail")
CHECK_FIELDS = ("name", "stage", "verdict", "blocking", "description")
#: How long an attempt holds its run without a sign of life (renewed at every catalog write of the
#: attempt: its start, each stage's checks). Decides only for owners this host cannot check (another
#: host's process, a Dagster run whose steps run in separate processes).
LEASE_S = 1800.0

def _row(obj) -> dict:
    out = {c.key: getattr(obj, c.key) for c in obj.__table__.columns}
    if isinstance(obj, InspectionRun) and out["checks"] is None:
        out["checks"] = []
    return {k: _utc(v) if isinstance(v, datetime) else v for k, v in out.items()}


def _check(doc: Any, i: int) -> dict:
    """One check verdict, validated (``checks[i].<field>`` named when wrong) and made JSON-safe."""
    if not isinstance(doc, dict):
        raise StoreError(f"expected a dict, got {type(doc).__name__}", field=f"checks[{i}]")
    for key in CHECK_FIELDS:
        if key not in doc:
            raise StoreError("missing", field=f"checks[{i}].{key}")
    if doc["verdict"] not in CHECK_VERDICTS:
        raise StoreError(f"expected one of {', '.join(CHECK_VERDICTS)}, got {doc['verdict']!r}",
                         field=f"checks[{i}].verdict")
    return _json_safe(doc)


class Catalog:
    """The run catalog at SQLAlchemy ``url``; without one, SQLite in the store folder ``store_root``
    (``default_catalog_url``: a store on ``s3://`` needs a ``url``).

    Opening it marks the attempts whose holder is gone ``interrupted`` (:meth:`mark_interrupted`),
    so every command and sensor that opens the catalog tells the truth about ingests that died.
    ``read_only`` (reader credentials): neither migrated nor marked, and every write refused."""

    def __init__(self, url: str | None = None, store_root: str | os.PathLike | None = None,
                 mark_interrupted: bool = True, read_only: bool = False):
        self.url, self.read_only = url or default_catalog_url(store_root), read_only
        try:
            self.engine, self._write_engine = make_engine(self.url)
            check_revision(self.engine) if read_only else upgrade(self.engine)
            if mark_interrupted and not read_only:
                self.mark_interrupted()
        except SQLAlchemyError as exc:
            if isinstance(exc, DBAPIError) and permission_error(exc, self.engine):
                raise permission_error(exc, self.engine) from None
            raise StoreError(f"cannot open the catalog: {str(exc).splitlines()[0]}",
                             file=self.engine.url.render_as_string(hide_password=True)
                             if hasattr(self, "engine") else self.url) from None

    def close(self) -> None:
        self.engine.dispose()

    def _session(self) -> Session:
        return Session(self.engine, expire_on_commit=False)

    def _write(self, fn):
        """``fn(session)`` in one write transaction, run again if it lost a race (catalog_db)."""
        return refuse_write(self.engine) if self.read_only else write_transaction(self._write_engine, fn)

    # ------------------------------------------------------------------ launchers, campaigns
    def _launcher(self, s: Session, launcher_id: Optional[str]) -> None:
        if launcher_id and s.get(Launcher, launcher_id) is None:
            s.add(Launcher(launcher_id=launcher_id, first_seen_at=utcnow()))
            s.flush()

    def _campaign(self, s: Session, launcher_id: Optional[str], name: Optional[str]) -> Optional[int]:
        if not launcher_id or not name:
            return None
        c = s.scalar(select(Campaign).where(Campaign.launcher_id == launcher_id, Campaign.name == name))
        now = utcnow()
        if c is None:
            c = Campaign(launcher_id=launcher_id, name=name, first_run_at=now, last_run_at=now)
            s.add(c)
            s.flush()
        else:
            c.last_run_at = now
        return c.campaign_id

    def launchers(self) -> list[dict]:
        with self._session() as s:
            return [_row(r) for r in s.scalars(select(Launcher).order_by(Launcher.launcher_id))]

    def campaigns(self, launcher_id: Optional[str] = None) -> list[dict]:
        with self._session() as s:
            q = select(Campaign).order_by(Campaign.launcher_id, Campaign.campaign_id)
            if launcher_id:
                q = q.where(Campaign.launcher_id == launcher_id)
            return [_row(r) for r in s.scalars(q)]

    # ------------------------------------------------------------------ runs
    # A run's ``status`` is what the store holds of it: ``ingested`` once a version is stored (and
    # from then on, whatever later attempts do), else its latest attempt's (received, processing,
    # failed, interrupted). ``last_attempt_*`` is the latest attempt; ``reason`` why a run that is
    # not stored failed.
    def received(self, run_id: str, source_path: str, launcher_id: Optional[str] = None,
                 shot_count: Optional[int] = None, campaign: Optional[str] = None) -> bool:
        """Record that a complete run was seen. True if it is new to the catalog; a run seen before
        keeps its history (its source path is updated)."""
        def tx(s: Session) -> bool:
            self._launcher(s, launcher_id)
            row = s.get(InspectionRun, run_id, with_for_update=True)
            if row is not None:
                row.source_path = str(source_path)
                return False
            s.add(InspectionRun(run_id=run_id, launcher_id=launcher_id, shot_count=shot_count,
                                campaign_id=self._campaign(s, launcher_id, campaign),
                                source_path=str(source_path), status="received", received_at=utcnow(), attempts=0))
            return True
        return self._write(tx)

    def started(self, run_id: str, source_path: str, config_hash: str, front_end: str,
                owner: Optional[str] = "this process", lease_s: float = LEASE_S) -> None:
        """A processing attempt begins (creates the row when the run was never ``received``). It is
        held by ``owner`` (``storage.lease`` text; default this process; None: by the lease alone)
        and a lease of ``lease_s`` seconds, renewed by every write of the attempt. A run already
        stored stays ``ingested`` while it is re-ingested; its ``last_attempt_status`` says
        ``processing``."""
        owner = this_owner() if owner == "this process" else owner

        def tx(s: Session) -> None:
            row = s.get(InspectionRun, run_id, with_for_update=True)
            now = utcnow()
            if row is None:
                row = InspectionRun(run_id=run_id, source_path=str(source_path), received_at=now, attempts=0)
                s.add(row)
            if row.status != "ingested":
                row.status, row.reason = "processing", None
                row.started_at, row.finished_at, row.duration_s = now, None, None
            row.config_hash, row.front_end = row.config_hash if row.status == "ingested" else config_hash, front_end
            row.last_attempt_status, row.last_attempt_reason = "processing", None
            row.last_attempt_started_at, row.last_attempt_finished_at = now, None
            row.owner, row.lease_expires_at = owner, now + timedelta(seconds=lease_s)
            row.attempts = (row.attempts or 0) + 1
            row.checks = []  # this attempt's checks are recorded afresh
        self._write(tx)

    def identify(self, run_id: str, launcher_id: Optional[str] = None, shot_count: Optional[int] = None,
                 campaign: Optional[str] = None) -> None:
        """Name the run's launcher, shot count and campaign as soon as its run.json gives them (at the
        start of an attempt), so that a run which then fails is listed under its launcher. Values not
        given are left as they are, and so is a stored (``ingested``) run: its stored version says."""
        def tx(s: Session) -> None:
            row = s.get(InspectionRun, run_id, with_for_update=True)
            if row is None or row.status == "ingested" or not (launcher_id or shot_count is not None or campaign):
                return
            if launcher_id:
                self._launcher(s, launcher_id)
                row.launcher_id = launcher_id
            if shot_count is not None:
                row.shot_count = int(shot_count)
            if campaign and (launcher_id or row.launcher_id):
                row.campaign_id = self._campaign(s, launcher_id or row.launcher_id, campaign)
        self._write(tx)

    def record_checks(self, run_id: str, checks: Iterable[dict]) -> list[dict]:
        """Merge check verdicts into the run's ``checks``, keyed by ``name``: a check recorded again
        replaces its earlier entry, in place; new ones are appended. Each is a dict with at least
        ``name``, ``stage``, ``verdict`` (pass, warn or fail), ``blocking`` and ``description``,
        stored as given (made JSON-safe: NaN and infinities become None). Returns the merged list.
        Renews the lease of an attempt in progress."""
        new = [_check(doc, i) for i, doc in enumerate(checks)]

        def tx(s: Session) -> list[dict]:
            row = s.get(InspectionRun, run_id, with_for_update=True)
            if row is None:
                raise StoreError(f"run {run_id!r} is not in the catalog", field="run_id")
            merged = {c["name"]: c for c in (row.checks or [])}
            for c in new:
                merged[c["name"]] = c  # dicts keep the first position of a key
            row.checks = list(merged.values())  # a new list: SQLAlchemy's JSON type tracks assignment only
            self._renew(row)
            return row.checks
        return self._write(tx)

    @staticmethod
    def _renew(row: InspectionRun, lease_s: float = LEASE_S) -> None:
        if row.last_attempt_status == "processing":
            row.lease_expires_at = utcnow() + timedelta(seconds=lease_s)

    def renew(self, run_id: str, lease_s: float = LEASE_S) -> None:
        """A sign of life of the attempt in progress: its lease runs ``lease_s`` seconds from now."""
        def tx(s: Session) -> None:
            row = s.get(InspectionRun, run_id, with_for_update=True)
            if row is not None:
                self._renew(row, lease_s)
        self._write(tx)

    def ingested(self, run_id: str, *, launcher_id: str, shot_count: int, campaign: Optional[str] = None,
                 n_frames: int, n_frames_skipped: int, rms_median_um: float, store_path: str,
                 timings_s: Optional[dict] = None, config_hash: Optional[str] = None) -> None:
        def tx(s: Session) -> None:
            self._launcher(s, launcher_id)
            row = s.get(InspectionRun, run_id, with_for_update=True)
            now = utcnow()
            if row is None:
                row = InspectionRun(run_id=run_id, source_path=store_path, received_at=now, attempts=1,
                                    last_attempt_started_at=now)
                s.add(row)
            row.status, row.reason = "ingested", None
            row.launcher_id, row.shot_count = launcher_id, int(shot_count)
            if campaign:
                row.campaign_id = self._campaign(s, launcher_id, campaign)
            row.n_frames, row.n_frames_skipped = int(n_frames), int(n_frames_skipped)
            row.rms_median_um, row.store_path = _finite(rms_median_um), str(store_path)
            row.timings_s = {k: float(v) for k, v in (timings_s or {}).items()}
            if config_hash:
                row.config_hash = config_hash
            begun = _utc(row.last_attempt_started_at or row.started_at)
            row.started_at, row.finished_at = begun, now
            row.duration_s = (now - begun).total_seconds() if begun else None
            row.last_attempt_status, row.last_attempt_reason, row.last_attempt_finished_at = "ingested", None, now
            row.owner, row.lease_expires_at = None, None
        self._write(tx)

    def _ended(self, run_id: str, status: str, reason: str, source_path: Optional[str] = None) -> None:
        def tx(s: Session) -> None:
            row = s.get(InspectionRun, run_id, with_for_update=True)
            now = utcnow()
            if row is None:
                row = InspectionRun(run_id=run_id, source_path=str(source_path or ""), received_at=now, attempts=1,
                                    status=status)
                s.add(row)
            if row.status != "ingested":  # a stored run stays ingested: only its attempt failed
                row.status, row.reason, row.finished_at = status, reason, now
                row.duration_s = (now - _utc(row.started_at)).total_seconds() if row.started_at else None
            row.last_attempt_status, row.last_attempt_reason, row.last_attempt_finished_at = status, reason, now
            row.owner, row.lease_expires_at = None, None
        self._write(tx)

    def failed(self, run_id: str, reason: str, source_path: Optional[str] = None) -> None:
        """The attempt failed (``reason``: one line naming the file and field). A run with a stored
        version stays ``ingested``: the failure is its ``last_attempt_*``."""
        self._ended(run_id, "failed", reason, source_path)

    def interrupted(self, run_id: str, reason: str) -> None:
        """The attempt was interrupted (killed, stopped); a stored run stays ``ingested``."""
        self._ended(run_id, "interrupted", reason)

    def mark_interrupted(self, now: Optional[datetime] = None) -> list[str]:
        """Mark ``interrupted`` every attempt in progress whose holder is gone: its owner process on
        this host no longer exists (``storage.lease.owner_alive``), or, when this host cannot tell
        (another host's, or no owner), its lease expired. Returns the run ids marked."""
        now = now or utcnow()
        with self._session() as s:
            candidates = [(r.run_id, r.owner) for r in s.scalars(
                select(InspectionRun).where(InspectionRun.last_attempt_status == "processing"))]
        marked = []
        for run_id, owner in candidates:
            alive = owner_alive(owner)

            def tx(s: Session) -> bool:
                row = s.get(InspectionRun, run_id, with_for_update=True)
                if row is None or row.last_attempt_status != "processing" or row.owner != owner:
                    return False  # finished, or a new attempt began, meanwhile
                lease = _utc(row.lease_expires_at)
                if alive or (alive is None and lease is not None and lease > now):
                    return False
                why = (f"the process {owner} that ingested it is gone" if alive is False
                       else f"its lease expired at {lease.isoformat() if lease else 'start'} without a sign of life")
                begun = _utc(row.last_attempt_started_at)
                when = f", attempt started {begun.isoformat(timespec='seconds')}" if begun else ""
                reason = f"interrupted: {why}{when}"
                if row.status != "ingested":
                    row.status, row.reason, row.finished_at = "interrupted", reason, now
                row.last_attempt_status, row.last_attempt_reason, row.last_attempt_finished_at = \
                    "interrupted", reason, now
                row.owner, row.lease_expires_at = None, None
                return True
            if self._write(tx):
                marked.append(run_id)
        return marked

    def run(self, run_id: str) -> Optional[dict]:
        with self._session() as s:
            row = s.get(InspectionRun, run_id)
            return _row(row) if row is not None else None

    def runs(self, launcher_id: Optional[str] = None, status: Optional[str] = None) -> list[dict]:
        with self._session() as s:
            q = select(InspectionRun).order_by(InspectionRun.launcher_id, InspectionRun.shot_count,
                                               InspectionRun.run_id)
            if launcher_id:
                q = q.where(InspectionRun.launcher_id == launcher_id)
            if status:
                q = q.where(InspectionRun.status == status)
            return [_row(r) for r in s.scalars(q)]

    # ------------------------------------------------------------------ alerts
    def alerts(self, launcher_id: Optional[str] = None, active_only: bool = False) -> list[dict]:
        with self._session() as s:
            q = select(Alert).order_by(Alert.alert_id)
            if launcher_id:
                q = q.where(Alert.launcher_id == launcher_id)
            if active_only:
                q = q.where(Alert.cleared_at.is_(None))
            return [_row(r) for r in s.scalars(q)]

    def acknowledge(self, alert_id: int, by: str, note: Optional[str] = None) -> Optional[dict]:
        """Acknowledge an alert (who, a note, now); returns the alert's row, None if there is no such
        alert. Acknowledging again replaces the earlier acknowledgement."""
        def tx(s: Session) -> Optional[dict]:
            s.execute(update(Alert).where(Alert.alert_id == alert_id).values(
                acknowledged_at=utcnow(), acknowledged_by=by, acknowledged_note=note))
            row = s.get(Alert, alert_id)
            return _row(row) if row is not None else None
        return self._write(tx)

    def sync_alerts(self, records: Iterable[dict], launcher_ids: Iterable[str]) -> dict:
        """Mirror the store's alerts (``pipelines.fleet.alert_records``: the limits file evaluated over
        each launcher's history) for ``launcher_ids``. An alert is one episode, keyed by launcher,
        region, metric, kind and the run that raised it: new episodes are raised, open ones take the
        latest level, value and message, and episodes the store has cleared are cleared here (with
        the run that cleared them). Acknowledgements are kept. Returns counts {'raised', 'updated',
        'cleared', 'active'}."""
        recs = list(records)
        launchers = set(launcher_ids)

        def tx(s: Session) -> dict:
            raised = updated = cleared = 0
            known = {(a.launcher_id, a.region, a.metric, a.kind, a.raised_run_id): a
                     for a in s.scalars(select(Alert).where(Alert.source == "limits",
                                                            Alert.launcher_id.in_(launchers)))}
            seen = set()
            for r in recs:
                key = (r["launcher_id"], r["region"], r["metric"], r.get("kind"), r.get("raised_run_id"))
                seen.add(key)
                a = known.get(key)
                if a is None:
                    a = Alert(launcher_id=r["launcher_id"], region=r["region"], metric=r["metric"],
                              kind=r.get("kind"), raised_run_id=r.get("raised_run_id"), source="limits",
                              raised_at=utcnow(), level=r["level"], value=float(r["value"]),
                              limit_value=float(r["threshold"]), message=r["message"], run_id=r.get("run_id"))
                    s.add(a)
                    known[key] = a
                    raised += 1
                elif a.cleared_at is None:
                    updated += 1
                a.level, a.value, a.limit_value = r["level"], float(r["value"]), float(r["threshold"])
                a.message, a.run_id, a.shot_count = r["message"], r.get("run_id"), r.get("shot_count")
                if r.get("status") == "cleared" and a.cleared_at is None:
                    a.cleared_at, a.cleared_run_id = utcnow(), r.get("cleared_run_id")
                    cleared += 1
            for key, a in known.items():  # episodes the store no longer has (history re-evaluated)
                if key not in seen and a.cleared_at is None:
                    a.cleared_at = utcnow()
                    cleared += 1
            active = sum(1 for a in known.values() if a.cleared_at is None)
            return {"raised": raised, "updated": updated, "cleared": cleared, "active": active}
        return self._write(tx)
