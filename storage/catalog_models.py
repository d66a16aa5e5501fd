"""The run catalog's tables (SQLAlchemy 2.x models). The schema itself is made by the Alembic
migrations in ``storage/migrations/versions``; these models must match the head revision."""
from __future__ import annotations

from datetime import datetime
from typing import Optional

from sqlalchemy import JSON, DateTime, Float, ForeignKey, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

__all__ = ["Alert", "Base", "Campaign", "InspectionRun", "Launcher"]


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
    # migration 0003: the verdicts of the run's checks in its latest attempt (Catalog.record_checks)
    checks: Mapped[Optional[list]] = mapped_column(JSON)
    # migration 0004: the latest attempt, apart from the run's status (a refused re-ingest of a stored
    # run leaves it 'ingested'), and who holds an attempt in progress (storage/lease.py owner text,
    # or None: held by the lease alone) until when
    last_attempt_status: Mapped[Optional[str]] = mapped_column(String(20), index=True)
    last_attempt_reason: Mapped[Optional[str]] = mapped_column(Text)
    last_attempt_started_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))
    last_attempt_finished_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))
    owner: Mapped[Optional[str]] = mapped_column(String(300))
    lease_expires_at: Mapped[Optional[datetime]] = mapped_column(DateTime(timezone=True))


class Alert(Base):
    """An alert episode mirrored from the store's limits evaluation (``Catalog.sync_alerts``)."""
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
    # migration 0002: alerts mirrored from the store's limits evaluation (pipelines/fleet.py);
    # migration 0003: 'limits' is the only source (the catalog's own thresholds are gone)
    source: Mapped[str] = mapped_column(String(20), default="limits", server_default="limits")
    kind: Mapped[Optional[str]] = mapped_column(String(20))
    raised_run_id: Mapped[Optional[str]] = mapped_column(String(200))
    shot_count: Mapped[Optional[int]] = mapped_column(Integer)
    cleared_run_id: Mapped[Optional[str]] = mapped_column(String(200))
    # migration 0005: the note of the acknowledgement (Catalog.acknowledge)
    acknowledged_note: Mapped[Optional[str]] = mapped_column(Text)
