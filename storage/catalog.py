"""The run catalog: launchers, campaigns, inspection runs, alerts and thresholds (SQLAlchemy 2.x).

One row per inspection run says what happened to it: ``received`` (seen complete in the inbox),
``processing``, ``ingested`` or ``failed`` with the reason, with the effective config hash and the
timings. Alerts are raised, acknowledged and cleared against thresholds.

The database is SQLite inside the store (``STORE/catalog.sqlite``) unless ``$BORE_CATALOG_URL`` (or the
``url`` argument) names another SQLAlchemy URL, e.g. ``postgresql+psycopg://user@host/bore``. The
schema is managed by Alembic; the migrations ship in ``storage/migrations`` and are applied on open.
"""
from __future__ import annotations

import math
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable, Optional

from sqlalchemy import (JSON, DateTime, Float, ForeignKey, Integer, String, Text, UniqueConstraint, create_engine,
                        event, select, update)
from sqlalchemy.engine import Engine
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column

from analytics.errors import StoreError

STATUSES = ("received", "processing", "ingested", "failed")
MIGRATIONS = Path(__file__).with_name("migrations")


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def _utc(value: Optional[datetime]) -> Optional[datetime]:
    """SQLite hands timestamps back naive; they were written in UTC."""
    if value is not None and value.tzinfo is None:
        return value.replace(tzinfo=timezone.utc)
    return value


class Base(DeclarativeBase):
    pass


class Launcher(Base):
    __tablename__ = "launchers"
    launcher_id: Mapped[str] = mapped_column(String(200), primary_key=True)
    first_seen_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    notes: Mapped[Optional[str]] = mapped_column(Text)


class Campaign(Base):
    __tablename__ = "campaigns"
    __table_args__ = (UniqueConstraint("launcher_id", "name"),)
    campaign_id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    launcher_id: Mapped[str] = mapped_column(ForeignKey("launchers.launcher_id"))
    name: Mapped[str] = mapped_column(String(200))
    first_run_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))
    last_run_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))


class InspectionRun(Base):
    __tablename__ = "inspection_runs"
    run_id: Mapped[str] = mapped_column(String(200), primary_key=True)
    launcher_id: Mapped[Optional[str]] = mapped_column(ForeignKey("launchers.launcher_id"))
    campaign_id: Mapped[Optional[int]] = mapped_column(ForeignKey("campaigns.campaign_id"))
    shot_count: Mapped[Optional[int]] = mapped_column(Integer)
    source_path: Mapped[str] = mapped_column(Text)
    status: Mapped[str] = mapped_column(String(20), index=True)
    reason: Mapped[Optional[str]] = mapped_column(Text)
    config_hash: Mapped[Optional[str]] = mapped_column(String(64))
    received_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    started_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))
    duration_s: Mapped[Optional[float]] = mapped_column(Float)
    timings_s: Mapped[Optional[dict]] = mapped_column(JSON)
    n_frames: Mapped[Optional[int]] = mapped_column(Integer)
    n_frames_skipped: Mapped[Optional[int]] = mapped_column(Integer)
    rms_median_um: Mapped[Optional[float]] = mapped_column(Float)
    store_path: Mapped[Optional[str]] = mapped_column(Text)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    front_end: Mapped[Optional[str]] = mapped_column(String(20))


class Threshold(Base):
    __tablename__ = "thresholds"
    __table_args__ = (UniqueConstraint("launcher_id", "region", "metric", "level"),)
    threshold_id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    launcher_id: Mapped[str] = mapped_column(String(200))  # '*' = every launcher
    region: Mapped[str] = mapped_column(String(100))       # '*' = every region
    metric: Mapped[str] = mapped_column(String(50))        # a region_summary column, e.g. p99_um
    level: Mapped[str] = mapped_column(String(20))         # warning | action
    direction: Mapped[str] = mapped_column(String(10))     # above | below
    limit_value: Mapped[float] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))


class Alert(Base):
    __tablename__ = "alerts"
    alert_id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    launcher_id: Mapped[str] = mapped_column(String(200), index=True)
    run_id: Mapped[Optional[str]] = mapped_column(String(200))
    region: Mapped[str] = mapped_column(String(100))
    metric: Mapped[str] = mapped_column(String(50))
    level: Mapped[str] = mapped_column(String(20))
    value: Mapped[float] = mapped_column(Float)
    limit_value: Mapped[float] = mapped_column(Float)
    message: Mapped[str] = mapped_column(Text)
    raised_at: Mapped[datetime] = mapped_column(DateTime(timezone=True))
    acknowledged_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))
    acknowledged_by: Mapped[Optional[str]] = mapped_column(String(200))
    cleared_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))
    # migration 0002: alerts mirrored from the store's limits evaluation (pipelines/fleet.py)
    source: Mapped[str] = mapped_column(String(20), default="thresholds", server_default="thresholds")
    kind: Mapped[Optional[str]] = mapped_column(String(20))
    raised_run_id: Mapped[Optional[str]] = mapped_column(String(200))
    shot_count: Mapped[Optional[int]] = mapped_column(Integer)
    cleared_run_id: Mapped[Optional[str]] = mapped_column(String(200))


def default_catalog_url(store_root: str | os.PathLike | None = None) -> str:
    """``$BORE_CATALOG_URL``, else SQLite in the store (``STORE/catalog.sqlite``)."""
    url = os.environ.get("BORE_CATALOG_URL")
    if url:
        return url
    if str(store_root or os.environ.get("BORE_STORE") or "").startswith("s3:/"):
        raise StoreError("a store on object storage needs the catalog's URL in BORE_CATALOG_URL",
                         field="BORE_CATALOG_URL")
    if store_root is None:
        from .store import default_store

        store_root = default_store()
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
HEAD_REVISION = "0002"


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
    return {k: _utc(v) if isinstance(v, datetime) else v for k, v in out.items()}


def _finite(x) -> Optional[float]:
    return None if x is None or not math.isfinite(float(x)) else float(x)


class Catalog:
    """The run catalog at ``url`` (default: ``default_catalog_url(store_root)``)."""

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

    # ------------------------------------------------------------------ thresholds and alerts
    def set_threshold(self, metric: str, limit_value: float, *, direction: str = "above", level: str = "warning",
                      launcher_id: str = "*", region: str = "*") -> None:
        if direction not in ("above", "below"):
            raise StoreError(f"expected 'above' or 'below', got {direction!r}", field="direction")
        with self._session() as s, s.begin():
            t = s.scalar(select(Threshold).where(Threshold.launcher_id == launcher_id, Threshold.region == region,
                                                 Threshold.metric == metric, Threshold.level == level))
            if t is None:
                s.add(Threshold(launcher_id=launcher_id, region=region, metric=metric, level=level,
                                direction=direction, limit_value=float(limit_value), created_at=utcnow()))
            else:
                t.direction, t.limit_value = direction, float(limit_value)

    def thresholds(self) -> list[dict]:
        with self._session() as s:
            return [_row(r) for r in s.scalars(select(Threshold).order_by(Threshold.threshold_id))]

    def alerts(self, launcher_id: Optional[str] = None, active_only: bool = False) -> list[dict]:
        with self._session() as s:
            q = select(Alert).order_by(Alert.alert_id)
            if launcher_id:
                q = q.where(Alert.launcher_id == launcher_id)
            if active_only:
                q = q.where(Alert.cleared_at.is_(None))
            return [_row(r) for r in s.scalars(q)]

    def acknowledge(self, alert_id: int, by: str) -> None:
        with self._session() as s, s.begin():
            s.execute(update(Alert).where(Alert.alert_id == alert_id).values(acknowledged_at=utcnow(),
                                                                            acknowledged_by=by))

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

    def evaluate_alerts(self, latest: Iterable[dict]) -> dict:
        """Compare each launcher's latest region summaries with the thresholds: raise an alert that is
        not active yet, clear active alerts whose condition no longer holds. ``latest`` are rows with
        launcher_id, run_id, region and the metric columns (e.g. the store's latest region_summary).
        Returns counts {'raised', 'cleared', 'active'}."""
        rows = list(latest)
        raised = cleared = 0
        with self._session() as s, s.begin():
            ths = list(s.scalars(select(Threshold)))
            active = {(a.launcher_id, a.region, a.metric, a.level): a
                      for a in s.scalars(select(Alert).where(Alert.cleared_at.is_(None)))}
            holding = set()
            for r in rows:
                for t in ths:
                    if t.launcher_id not in ("*", r["launcher_id"]) or t.region not in ("*", r["region"]):
                        continue
                    v = r.get(t.metric)
                    if v is None or not math.isfinite(float(v)):
                        continue
                    over = v > t.limit_value if t.direction == "above" else v < t.limit_value
                    if not over:
                        continue
                    key = (r["launcher_id"], r["region"], t.metric, t.level)
                    holding.add(key)
                    if key not in active:
                        a = Alert(launcher_id=r["launcher_id"], run_id=r["run_id"], region=r["region"],
                                  metric=t.metric, level=t.level, value=float(v), limit_value=t.limit_value,
                                  message=(f"{r['region']} {t.metric} {v:.1f} is {t.direction} the {t.level} "
                                           f"limit {t.limit_value:g} (run {r['run_id']})"),
                                  raised_at=utcnow())
                        s.add(a)
                        active[key] = a
                        raised += 1
            launchers = {r["launcher_id"] for r in rows}
            for key, a in active.items():
                if key[0] in launchers and key not in holding and a.cleared_at is None:
                    a.cleared_at = utcnow()
                    cleared += 1
            n_active = sum(1 for a in active.values() if a.cleared_at is None)
        return {"raised": raised, "cleared": cleared, "active": n_active}
