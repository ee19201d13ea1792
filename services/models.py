"""The service's state (SQLAlchemy 2 ORM): the database is the source of truth (DESIGN 7).

Tables: ``api_keys``, ``episodes``, ``upload_parts``, ``stage_runs`` (one row per episode and
stage: status, attempt, lease and heartbeat, celery id, input hash, artifact key, error),
``qc_results``, ``webhook_deliveries`` and ``events`` (an append-only log of state changes, the
dashboard's throughput source). Every timestamp is naive UTC (the same on PostgreSQL and
SQLite). The schema is created by the Alembic migrations in ``migrations/``, never by
``create_all`` outside tests of the migrations themselves.
"""

from __future__ import annotations

import datetime as dt
import uuid
from typing import Any

from sqlalchemy import (JSON, BigInteger, Boolean, DateTime, Float, ForeignKey, Index, Integer,
                        MetaData, String, Text, UniqueConstraint)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING = {"ix": "ix_%(column_0_label)s", "uq": "uq_%(table_name)s_%(column_0_name)s",
          "ck": "ck_%(table_name)s_%(constraint_name)s",
          "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
          "pk": "pk_%(table_name)s"}

# Episode states (DESIGN 7).
UPLOADING, QUEUED, RUNNING, FAILED, QC_FAILED, PUBLISHED, CANCELED = (
    "uploading", "queued", "running", "failed", "qc_failed", "published", "canceled")
EPISODE_STATES = (UPLOADING, QUEUED, RUNNING, FAILED, QC_FAILED, PUBLISHED, CANCELED)
ACTIVE_STATES = (QUEUED, RUNNING)
TERMINAL_STATES = (FAILED, QC_FAILED, PUBLISHED, CANCELED)

# Stage-run statuses.
PENDING, SUCCEEDED = "pending", "succeeded"
RUN_STATUSES = (PENDING, QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED)
RUN_TERMINAL = (SUCCEEDED, FAILED, CANCELED)


def utcnow() -> dt.datetime:
    """Now, naive UTC (microseconds kept)."""
    return dt.datetime.now(dt.timezone.utc).replace(tzinfo=None)


def new_id() -> str:
    """A random 32-hex-digit id."""
    return uuid.uuid4().hex


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON}


class ApiKey(Base):
    """An API key: only its SHA-256 is stored; ``prefix`` is the public part shown in lists."""

    __tablename__ = "api_keys"
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    prefix: Mapped[str] = mapped_column(String(16), unique=True)
    key_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    project: Mapped[str] = mapped_column(String(100), index=True)
    scopes: Mapped[str] = mapped_column(String(200))  # comma-separated
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    last_used_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)


class Episode(Base):
    """One uploaded recording and its processing."""

    __tablename__ = "episodes"
    __table_args__ = (UniqueConstraint("project", "idempotency_key", name="uq_episodes_project_idem"),
                      Index("ix_episodes_project_sha256", "project", "sha256"),
                      Index("ix_episodes_project_state", "project", "state"))
    id: Mapped[str] = mapped_column(String(32), primary_key=True, default=new_id)
    project: Mapped[str] = mapped_column(String(100))
    name: Mapped[str] = mapped_column(String(300), default="")
    meta: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    state: Mapped[str] = mapped_column(String(16), default=UPLOADING)
    idempotency_key: Mapped[str | None] = mapped_column(String(200), nullable=True)
    expected_size: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    expected_sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    size_bytes: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    sha256: Mapped[str | None] = mapped_column(String(64), nullable=True)
    recording_key: Mapped[str | None] = mapped_column(String(500), nullable=True)
    recording_summary: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # user inputs sent before commit: name -> {"key", "sha256", "size_bytes"}
    inputs: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    plan: Mapped[list[Any]] = mapped_column(JSON, default=list)
    duplicate_of: Mapped[str | None] = mapped_column(String(32), nullable=True)
    webhook_url: Mapped[str | None] = mapped_column(String(2000), nullable=True)
    webhook_secret: Mapped[str | None] = mapped_column(String(200), nullable=True)
    last_error: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    publish_count: Mapped[int] = mapped_column(Integer, default=0)
    created_by: Mapped[str | None] = mapped_column(String(32), nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow, index=True)
    updated_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow, onupdate=utcnow)
    committed_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    published_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)


class UploadPart(Base):
    """One received part of an upload; a re-sent part overwrites the row and the object."""

    __tablename__ = "upload_parts"
    episode_id: Mapped[str] = mapped_column(String(32), ForeignKey("episodes.id", ondelete="CASCADE"),
                                            primary_key=True)
    number: Mapped[int] = mapped_column(Integer, primary_key=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    key: Mapped[str] = mapped_column(String(500))
    received_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class StageRun(Base):
    """The run of one stage of one episode (attempts counted, the latest kept)."""

    __tablename__ = "stage_runs"
    __table_args__ = (UniqueConstraint("episode_id", "stage", name="uq_stage_runs_episode_stage"),
                      Index("ix_stage_runs_status", "status"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    episode_id: Mapped[str] = mapped_column(String(32), ForeignKey("episodes.id", ondelete="CASCADE"))
    stage: Mapped[str] = mapped_column(String(50))
    status: Mapped[str] = mapped_column(String(16), default=PENDING)
    attempt: Mapped[int] = mapped_column(Integer, default=0)
    input_hash: Mapped[str | None] = mapped_column(String(64), nullable=True)
    artifact_key: Mapped[str | None] = mapped_column(String(500), nullable=True)
    celery_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    lease_owner: Mapped[str | None] = mapped_column(String(200), nullable=True)
    lease_token: Mapped[int] = mapped_column(Integer, default=0)
    lease_expires_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    dispatched_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    dispatch_count: Mapped[int] = mapped_column(Integer, default=0)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    message: Mapped[str] = mapped_column(String(500), default="")
    wall_time_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    peak_rss_bytes: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    reused: Mapped[bool] = mapped_column(Boolean, default=False)
    summary: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
    error: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)


class QcResult(Base):
    """The QC verdict of an episode (``qc.json`` of its qc stage) and any reviewer override."""

    __tablename__ = "qc_results"
    episode_id: Mapped[str] = mapped_column(String(32), ForeignKey("episodes.id", ondelete="CASCADE"),
                                            primary_key=True)
    verdict: Mapped[str] = mapped_column(String(8))
    gates: Mapped[list[Any]] = mapped_column(JSON, default=list)
    failing_gates: Mapped[list[Any]] = mapped_column(JSON, default=list)
    fitted_scale: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    override_verdict: Mapped[str | None] = mapped_column(String(8), nullable=True)
    override_reason: Mapped[str | None] = mapped_column(Text, nullable=True)
    override_by: Mapped[str | None] = mapped_column(String(32), nullable=True)
    override_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)

    @property
    def effective_verdict(self) -> str:
        return self.override_verdict or self.verdict


class WebhookDelivery(Base):
    """One completion notification to an episode's webhook URL."""

    __tablename__ = "webhook_deliveries"
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    episode_id: Mapped[str] = mapped_column(String(32), ForeignKey("episodes.id", ondelete="CASCADE"),
                                            index=True)
    event: Mapped[str] = mapped_column(String(32))
    payload: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    status: Mapped[str] = mapped_column(String(16), default=PENDING)  # pending, delivered, failed
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    last_status_code: Mapped[int | None] = mapped_column(Integer, nullable=True)
    last_error: Mapped[str | None] = mapped_column(Text, nullable=True)
    next_attempt_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    delivered_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True)


class Event(Base):
    """An append-only log line: an episode or stage changed state."""

    __tablename__ = "events"
    __table_args__ = (Index("ix_events_kind_at", "kind", "at"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    episode_id: Mapped[str] = mapped_column(String(32), ForeignKey("episodes.id", ondelete="CASCADE"),
                                            index=True)
    project: Mapped[str] = mapped_column(String(100))
    at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    kind: Mapped[str] = mapped_column(String(32))  # e.g. state:published, stage:succeeded
    stage: Mapped[str | None] = mapped_column(String(50), nullable=True)
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)
