"""The run catalog: launchers, campaigns, inspection runs with their checks, and alerts (SQLAlchemy 2.x).

One row per inspection run says what happened to it: ``received`` (seen complete in the inbox),
``processing``, ``ingested`` or ``failed`` with the reason, with the effective config hash, the
timings and the verdicts of its checks (:meth:`Catalog.record_checks`). Alerts are not evaluated
here: the one alert engine is the limits file over each launcher's history (pipelines/fleet.py),
mirrored into the catalog by :meth:`Catalog.sync_alerts`, where they are acknowledged.

The database is the ``url`` argument, a SQLAlchemy URL such as ``postgresql+psycopg://user@host/bore``,
or else SQLite inside the store folder (``STORE/catalog.sqlite``). Nothing here reads the environment
(``$BORE_CATALOG_URL`` is read by pipelines/settings.py). The tables are in ``storage.catalog_models``;
the schema is managed by Alembic: the migrations ship in ``storage/migrations`` and are applied on open.
"""
from __future__ import annotations

import math
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Optional

from sqlalchemy import create_engine, event, select, update
from sqlalchemy.engine import Engine
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

from analytics.errors import StoreError

from .catalog_models import Alert, Base, Campaign, InspectionRun, Launcher

__all__ = ["Base", "CHECK_VERDICTS", "Catalog", "HEAD_REVISION", "MIGRATIONS", "STATUSES", "default_catalog_url",
           "upgrade"]

STATUSES = ("received", "processing", "ingested", "failed")
CHECK_VERDICTS = ("pass", "warn", "fail")
CHECK_FIELDS = ("name", "stage", "verdict", "blocking", "description")
MIGRATIONS = Path(__file__).with_name("migrations")


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def _utc(value: Optional[datetime]) -> Optional[datetime]:
    """SQLite hands timestamps back naive; they were written in UTC."""
    if value is not None and value.tzinfo is None:
        return value.replace(tzinfo=timezone.utc)
    return value


def default_catalog_url(store_root: str | os.PathLike | None) -> str:
    """The catalog's URL when none is given: SQLite in the store folder (``STORE/catalog.sqlite``,
    the folder is created). A store on object storage has no folder for it: the catalog then needs a
    database URL (``$BORE_CATALOG_URL``)."""
    if store_root is None:
        raise StoreError("the catalog needs a database URL or a store folder", field="BORE_CATALOG_URL")
    if str(store_root).startswith("s3:/"):
        raise StoreError(f"a store on object storage ({store_root}) needs the catalog's database URL",
                         field="BORE_CATALOG_URL")
    root = Path(store_root).absolute()
    root.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{root / 'catalog.sqlite'}"


def _sqlite_pragmas(dbapi_conn, _record) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()


#: The newest migration in storage/migrations/versions (a test checks it is Alembic's head). A
#: catalog already there is opened without importing Alembic (a fifth of a second per CLI call).
HEAD_REVISION = "0005"


def _current_revision(engine: Engine) -> str | None:
    from sqlalchemy import inspect as sa_inspect

    with engine.connect() as conn:
        if not sa_inspect(conn).has_table("alembic_version"):
            return None
        return conn.exec_driver_sql("SELECT version_num FROM alembic_version").scalar()


def upgrade(engine: Engine) -> None:
    """Apply the shipped Alembic migrations up to head (no-op when current)."""
    if _current_revision(engine) == HEAD_REVISION:
        return
    from alembic import command
    from alembic.config import Config
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    head = ScriptDirectory.from_config(cfg).get_current_head()
    with engine.connect() as conn:
        if MigrationContext.configure(conn).get_current_revision() == head:
            return
    with engine.begin() as conn:
        if conn.dialect.name == "postgresql":  # one migrator at a time across processes
            conn.exec_driver_sql("SELECT pg_advisory_xact_lock(74616001)")
        elif conn.dialect.name == "sqlite":
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")


def _row(obj) -> dict:
    out = {c.key: getattr(obj, c.key) for c in obj.__table__.columns}
    if isinstance(obj, InspectionRun) and out["checks"] is None:
        out["checks"] = []
    return {k: _utc(v) if isinstance(v, datetime) else v for k, v in out.items()}


def _json_safe(value: Any) -> Any:
    """``value`` as JSON can hold it: NaN and infinities become None, NumPy scalars Python ones,
    tuples lists, anything else unknown its ``str``."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # a NumPy scalar
        return _json_safe(value.item())
    return str(value)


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


def _finite(x) -> Optional[float]:
    return None if x is None or not math.isfinite(float(x)) else float(x)


class Catalog:
    """The run catalog at SQLAlchemy ``url``; without one, SQLite in the store folder ``store_root``
    (``default_catalog_url``: a store on ``s3://`` needs a ``url``)."""

    def __init__(self, url: str | None = None, store_root: str | os.PathLike | None = None):
        self.url = url or default_catalog_url(store_root)
        try:
            kwargs: dict[str, Any] = {"future": True}
            if self.url.startswith("sqlite"):
                kwargs["connect_args"] = {"timeout": 30}
            self.engine = create_engine(self.url, **kwargs)
            if self.engine.dialect.name == "sqlite":
                event.listen(self.engine, "connect", _sqlite_pragmas)
            upgrade(self.engine)
        except SQLAlchemyError as exc:
            raise StoreError(f"cannot open the catalog: {str(exc).splitlines()[0]}",
                             file=self.engine.url.render_as_string(hide_password=True)
                             if hasattr(self, "engine") else self.url) from None

    def close(self) -> None:
        self.engine.dispose()

    def _session(self) -> Session:
        return Session(self.engine, expire_on_commit=False)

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
    def received(self, run_id: str, source_path: str, launcher_id: Optional[str] = None,
                 shot_count: Optional[int] = None, campaign: Optional[str] = None) -> bool:
        """Record that a complete run was seen. True if it is new to the catalog; a run seen before
        keeps its history (its source path is updated)."""
        with self._session() as s, s.begin():
            self._launcher(s, launcher_id)
            row = s.get(InspectionRun, run_id)
            if row is not None:
                row.source_path = str(source_path)
                return False
            s.add(InspectionRun(run_id=run_id, launcher_id=launcher_id, shot_count=shot_count,
                                campaign_id=self._campaign(s, launcher_id, campaign),
                                source_path=str(source_path), status="received", received_at=utcnow(), attempts=0))
            return True

    def started(self, run_id: str, source_path: str, config_hash: str, front_end: str) -> None:
        """A processing attempt begins (creates the row when the run was never ``received``)."""
        with self._session() as s, s.begin():
            row = s.get(InspectionRun, run_id)
            if row is None:
                row = InspectionRun(run_id=run_id, source_path=str(source_path), received_at=utcnow(), attempts=0)
                s.add(row)
            row.status, row.reason, row.config_hash, row.front_end = "processing", None, config_hash, front_end
            row.started_at, row.finished_at, row.duration_s = utcnow(), None, None
            row.attempts = (row.attempts or 0) + 1
            row.checks = []  # this attempt's checks are recorded afresh

    def identify(self, run_id: str, launcher_id: Optional[str] = None, shot_count: Optional[int] = None,
                 campaign: Optional[str] = None) -> None:
        """Name the run's launcher, shot count and campaign as soon as its run.json gives them (at the
        start of an attempt), so that a run which then fails is listed under its launcher. Values
        not given are left as they are."""
        if not (launcher_id or shot_count is not None or campaign):
            return
        with self._session() as s, s.begin():
            row = s.get(InspectionRun, run_id)
            if row is None:
                return
            if launcher_id:
                self._launcher(s, launcher_id)
                row.launcher_id = launcher_id
            if shot_count is not None:
                row.shot_count = int(shot_count)
            if campaign and (launcher_id or row.launcher_id):
                row.campaign_id = self._campaign(s, launcher_id or row.launcher_id, campaign)

    def record_checks(self, run_id: str, checks: Iterable[dict]) -> list[dict]:
        """Merge check verdicts into the run's ``checks``, keyed by ``name``: a check recorded again
        replaces its earlier entry, in place; new ones are appended. Each is a dict with at least
        ``name``, ``stage``, ``verdict`` (pass, warn or fail), ``blocking`` and ``description``,
        stored as given (made JSON-safe: NaN and infinities become None). Returns the merged list."""
        new = [_check(doc, i) for i, doc in enumerate(checks)]
        with self._session() as s, s.begin():
            row = s.get(InspectionRun, run_id)
            if row is None:
                raise StoreError(f"run {run_id!r} is not in the catalog", field="run_id")
            merged = {c["name"]: c for c in (row.checks or [])}
            for c in new:
                merged[c["name"]] = c  # dicts keep the first position of a key
            row.checks = list(merged.values())  # a new list: SQLAlchemy's JSON type tracks assignment only
            return row.checks

    def ingested(self, run_id: str, *, launcher_id: str, shot_count: int, campaign: Optional[str] = None,
                 n_frames: int, n_frames_skipped: int, rms_median_um: float, store_path: str,
                 timings_s: Optional[dict] = None, config_hash: Optional[str] = None) -> None:
        with self._session() as s, s.begin():
            self._launcher(s, launcher_id)
            row = s.get(InspectionRun, run_id)
            if row is None:
                row = InspectionRun(run_id=run_id, source_path=store_path, received_at=utcnow(), attempts=1)
                s.add(row)
            now = utcnow()
            row.status, row.reason = "ingested", None
            row.launcher_id, row.shot_count = launcher_id, int(shot_count)
            if campaign:
                row.campaign_id = self._campaign(s, launcher_id, campaign)
            row.n_frames, row.n_frames_skipped = int(n_frames), int(n_frames_skipped)
            row.rms_median_um, row.store_path = _finite(rms_median_um), str(store_path)
            row.timings_s = {k: float(v) for k, v in (timings_s or {}).items()}
            if config_hash:
                row.config_hash = config_hash
            row.finished_at = now
            row.duration_s = (now - _utc(row.started_at)).total_seconds() if row.started_at else None

    def failed(self, run_id: str, reason: str, source_path: Optional[str] = None) -> None:
        with self._session() as s, s.begin():
            row = s.get(InspectionRun, run_id)
            if row is None:
                row = InspectionRun(run_id=run_id, source_path=str(source_path or ""), received_at=utcnow(), attempts=1)
                s.add(row)
            now = utcnow()
            row.status, row.reason, row.finished_at = "failed", reason, now
            row.duration_s = (now - _utc(row.started_at)).total_seconds() if row.started_at else None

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
        with self._session() as s, s.begin():
            s.execute(update(Alert).where(Alert.alert_id == alert_id).values(acknowledged_at=utcnow(),
                                                                            acknowledged_by=by,
                                                                            acknowledged_note=note))
            row = s.get(Alert, alert_id)
            return _row(row) if row is not None else None

    def sync_alerts(self, records: Iterable[dict], launcher_ids: Iterable[str]) -> dict:
        """Mirror the store's alerts (``pipelines.fleet.alert_records``: the limits file evaluated over
        each launcher's history) for ``launcher_ids``. An alert is one episode, keyed by launcher,
        region, metric, kind and the run that raised it: new episodes are raised, open ones take the
        latest level, value and message, and episodes the store has cleared are cleared here (with
        the run that cleared them). Acknowledgements are kept. Returns counts {'raised', 'updated',
        'cleared', 'active'}."""
        recs = list(records)
        launchers = set(launcher_ids)
        raised = updated = cleared = 0
        with self._session() as s, s.begin():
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
