"""The database tables: runs and their files, fits (the job table) and the runs each fit uses.

The ``fits`` table is the truth about every job: its status, progress, cancel flag and result live
there, written by the worker process that runs it, so that any request (or a restarted server)
sees the same state.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

__all__ = ["ACTIVE_STATUSES", "Base", "FitRow", "FitRunRow", "FitUnitRow", "RunFileRow", "RunRow",
           "new_id", "utcnow"]

# Of the statuses a fit goes through (app.schemas.FitStatus), those in which it holds its runs.
ACTIVE_STATUSES = ("queued", "running")


def utcnow() -> datetime:
    return datetime.now(UTC)


def new_id() -> str:
    """A fresh run or fit id."""
    return uuid.uuid4().hex


class UTCDateTime(TypeDecorator):
    """Timezone-aware UTC datetimes on every backend (SQLite stores them naive)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    type_annotation_map = {dict[str, Any]: JSON, list[Any]: JSON, datetime: UTCDateTime}


class RunRow(Base):
    """One uploaded run: how to rebuild it from its files, and its inspect summary."""

    __tablename__ = "runs"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    # sha256 of the bytes *and* the interpretation (name, payload, speed, channel map): the same
    # upload twice is the same run, the same bytes read differently are two runs sharing blobs.
    upload_key: Mapped[str] = mapped_column(String(64), unique=True)
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    name: Mapped[str] = mapped_column(String(255))
    format: Mapped[str] = mapped_column(String(32))
    payload_kg: Mapped[float | None] = mapped_column(Float, index=True)
    speed_kmh: Mapped[float | None] = mapped_column(Float)
    n_samples: Mapped[int] = mapped_column(Integer)
    build_options: Mapped[dict[str, Any]] = mapped_column(JSON)
    channels_used: Mapped[dict[str, Any]] = mapped_column(JSON)
    summary: Mapped[dict[str, Any]] = mapped_column(JSON)
    warnings: Mapped[list[Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)

    files: Mapped[list[RunFileRow]] = relationship(
        back_populates="run", order_by="RunFileRow.position", cascade="all, delete-orphan",
        lazy="selectin",
    )


class RunFileRow(Base):
    """A file of a run (primary first); the bytes are the blob named by ``sha256``."""

    __tablename__ = "run_files"

    run_id: Mapped[str] = mapped_column(
        String(32), ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True
    )
    position: Mapped[int] = mapped_column(Integer, primary_key=True)
    # The caller's file name: for messages and pairing only, never a path.
    name: Mapped[str] = mapped_column(String(255))
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)

    run: Mapped[RunRow] = relationship(back_populates="files")


class FitRow(Base):
    """One fit job."""

    __tablename__ = "fits"
    __table_args__ = (Index("ix_fits_status_created", "status", "created_at"),
                      Index("ix_fits_status_lease", "status", "lease_until"))

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    # As the client sent it (echoed by GET /fits/{id}) ...
    request: Mapped[dict[str, Any]] = mapped_column(JSON)
    # ... and as the engine fits it (FitOptions.to_dict(); None for fits queued before 0002).
    options: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    run_ids: Mapped[list[Any]] = mapped_column(JSON)
    idempotency_key: Mapped[str | None] = mapped_column(String(255), unique=True)
    request_sha256: Mapped[str] = mapped_column(String(64))
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    best_cost_rms_N: Mapped[float | None] = mapped_column("best_cost_rms_n", Float)
    progress_detail: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    # "user" (DELETE /fits/{id}: the fit ends cancelled) or "shutdown" (the server is stopping:
    # the fit ends failed, saying it was interrupted).
    cancel_reason: Mapped[str | None] = mapped_column(String(32))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    updated_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    worker_pid: Mapped[int | None] = mapped_column(Integer)
    # The lease (app.fit_store): which replica runs the fit and until when (database clock) ...
    owner: Mapped[str | None] = mapped_column(String(128))
    lease_until: Mapped[datetime | None] = mapped_column(UTCDateTime)
    # ... how many times it was claimed (the fencing token of every write from an execution) ...
    attempt: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    # ... and how many of its leases expired with the fit running (its owner presumed dead).
    leases_lost: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    report: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    artifacts: Mapped[list[Any] | None] = mapped_column(JSON)


class FitRunRow(Base):
    """Which runs a fit uses: what makes ``DELETE /runs/{id}`` refuse while a fit is active."""

    __tablename__ = "fit_runs"

    fit_id: Mapped[str] = mapped_column(
        String(32), ForeignKey("fits.id", ondelete="CASCADE"), primary_key=True
    )
    run_id: Mapped[str] = mapped_column(String(32), ForeignKey("runs.id"), primary_key=True, index=True)


class FitUnitRow(Base):
    """One load case of a fit spread over a cluster (app.fit_store, "units"); the local pool
    runs whole fits and writes none."""

    __tablename__ = "fit_units"

    fit_id: Mapped[str] = mapped_column(
        String(32), ForeignKey("fits.id", ondelete="CASCADE"), primary_key=True
    )
    unit: Mapped[int] = mapped_column(Integer, primary_key=True)
    # The fit's claim these units belong to: a unit of an earlier claim writes nothing.
    fit_attempt: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default="queued", server_default="queued")
    # How many times the unit was started: the fencing token of its execution's writes.
    attempt: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    worker: Mapped[str | None] = mapped_column(String(255))
    weight: Mapped[float] = mapped_column(Float, default=1.0, server_default="1")
    progress: Mapped[float] = mapped_column(Float, default=0.0, server_default="0")
    budget_s: Mapped[float | None] = mapped_column(Float)
    # The runs of this load case: all its execution reads (the last one reads every run).
    run_ids: Mapped[list[Any] | None] = mapped_column(JSON)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    updated_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


class FitFileRow(Base):
    """A file of a fit in the store (``fits/<id>/<path>``: its reports, plot data and the plots
    drawn since) and the sha256 every read of it is checked against (app.fit_files)."""

    __tablename__ = "fit_files"

    fit_id: Mapped[str] = mapped_column(
        String(32), ForeignKey("fits.id", ondelete="CASCADE"), primary_key=True
    )
    path: Mapped[str] = mapped_column(String(255), primary_key=True)
    sha256: Mapped[str] = mapped_column(String(64))
    size_bytes: Mapped[int] = mapped_column(Integer)
