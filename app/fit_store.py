"""Fits at rest: every state change of a fit row, and the only SQL on the ``fits`` table.

A fit's life::

    create -> queued --claim--> running --finish_succeeded--> succeeded
                 |                 |------finish_failed-----> failed
                 |                 `------finish_cancelled--> cancelled   (cancel flag set)
                 `--cancel------------------------------------> cancelled

Each transition is one guarded ``UPDATE ... WHERE status = <expected>``, so whoever loses a race
(a cancel against a claim, a restarted server against an orphaned worker) sees ``rowcount == 0``
and does nothing. The functions that a worker calls take the fit id; they are where a lease or a
fencing token would be checked.

Crash recovery (choice: **fail, do not re-queue**): at start-up every row left ``running`` is
marked ``failed`` with :data:`INTERRUPTED` saying the server stopped while it ran and that the
same request can be sent again. Re-queuing would be friendlier for a plain restart, but a fit that
brought the server down (memory, a native crash) would bring it down again on every start.
``queued`` rows never started and simply run.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

from sqlalchemy import delete, func, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, defer, sessionmaker

from app.errors import Conflict, IdempotencyKeyReused, NotFound
from app.tables import ACTIVE_STATUSES, FitRow, FitRunRow, RunRow, new_id, utcnow

__all__ = [
    "INTERRUPTED",
    "ClaimedFit",
    "FitJob",
    "Progress",
    "active_fits_of_run",
    "cancel",
    "claim_next",
    "count_queued",
    "create",
    "find_by_idempotency_key",
    "finish_cancelled",
    "finish_failed",
    "finish_succeeded",
    "forget_run",
    "get",
    "list_fits",
    "record_progress",
    "recover_interrupted",
    "replay",
    "request_shutdown",
    "start",
    "unclaim",
]

INTERRUPTED = ("interrupted: the server stopped while this fit was running ({why}); nothing of "
               "it was kept. Submit it again (POST /fits with the same body).")


def _update(session: Session, *where, **values: Any) -> int:
    return session.execute(update(FitRow).where(*where).values(**values)
                           .execution_options(synchronize_session=False)).rowcount


# -- reads ------------------------------------------------------------------------------------

def get(session: Session, fit_id: str) -> FitRow:
    """The fit ``fit_id``; :class:`NotFound` if there is none."""
    row = session.get(FitRow, fit_id)
    if row is None:
        raise NotFound(f"no fit {fit_id}; POST /fits starts one")
    return row


def list_fits(session: Session, *, status: str | None = None, limit: int = 100,
              offset: int = 0) -> list[FitRow]:
    """Fits newest first, without their reports (tens of kB of JSON each, neither loaded nor
    parsed for a listing)."""
    stmt = (select(FitRow).options(defer(FitRow.report))
            .order_by(FitRow.created_at.desc(), FitRow.id))
    if status is not None:
        stmt = stmt.where(FitRow.status == status)
    return list(session.scalars(stmt.offset(offset).limit(limit)))


def find_by_idempotency_key(session: Session, key: str) -> FitRow | None:
    return session.scalar(select(FitRow).where(FitRow.idempotency_key == key))


def active_fits_of_run(session: Session, run_id: str) -> list[tuple[str, str]]:
    """``(fit id, status)`` of the queued or running fits that use run ``run_id``."""
    return [(fid, status) for fid, status in session.execute(
        select(FitRow.id, FitRow.status).join(FitRunRow, FitRunRow.fit_id == FitRow.id)
        .where(FitRunRow.run_id == run_id, FitRow.status.in_(ACTIVE_STATUSES)))]


def forget_run(session: Session, run_id: str) -> None:
    """Unlink a run being deleted from the fits that used it (finished fits keep their reports;
    the caller commits)."""
    session.execute(delete(FitRunRow).where(FitRunRow.run_id == run_id))


def count_queued(factory: sessionmaker[Session]) -> int:
    with factory() as session:
        return int(session.scalar(select(func.count()).select_from(FitRow)
                                  .where(FitRow.status == "queued")) or 0)


# -- create -----------------------------------------------------------------------------------

def replay(existing: FitRow, digest: str, key: str) -> FitRow:
    """The fit an ``Idempotency-Key`` created, if ``digest`` is the same request's."""
    if existing.request_sha256 != digest:
        raise IdempotencyKeyReused(f"Idempotency-Key {key!r} was used for another request (fit "
                                   f"{existing.id}); use a new key for a new request",
                                   fit_id=existing.id)
    return existing


def create(factory: sessionmaker[Session], *, request: dict[str, Any], options: dict[str, Any],
           run_ids: Sequence[str], digest: str, idempotency_key: str | None = None) -> FitRow:
    """Queue a fit: the client's ``request`` (echoed back as sent) beside the engine's
    ``options`` (``FitOptions.to_dict()``, what the worker fits).

    Raises
    ------
    Conflict
        A run was deleted meanwhile.
    IdempotencyKeyReused
        The same key won a race with another request.
    """
    now = utcnow()
    row = FitRow(id=new_id(), status="queued", request=request, options=options,
                 run_ids=list(run_ids), idempotency_key=idempotency_key or None,
                 request_sha256=digest, progress=0.0, cancel_requested=False, created_at=now,
                 updated_at=now)
    with factory() as session:
        try:
            session.add(row)
            session.flush()  # the fits row first: fit_runs rows reference it
            session.add_all([FitRunRow(fit_id=row.id, run_id=i) for i in run_ids])
            session.commit()
        except IntegrityError:
            session.rollback()
            existing = find_by_idempotency_key(session, idempotency_key) if idempotency_key \
                else None
            if existing is None:
                raise Conflict("a run of this fit was deleted while the fit was being created; "
                               "upload it again") from None
            return replay(existing, digest, idempotency_key)
    return row


# -- the runner's transitions -----------------------------------------------------------------

@dataclass(frozen=True)
class ClaimedFit:
    """A fit this server took to run (what an executor needs to start it)."""

    id: str


def claim_next(factory: sessionmaker[Session]) -> ClaimedFit | None:
    """Take the oldest queued fit (``queued`` -> ``running``), or ``None`` when none is left."""
    with factory() as session:
        candidates = list(session.scalars(
            select(FitRow.id).where(FitRow.status == "queued", FitRow.cancel_requested.is_(False))
            .order_by(FitRow.created_at, FitRow.id).limit(8)))
        for fit_id in candidates:
            now = utcnow()
            if _update(session, FitRow.id == fit_id, FitRow.status == "queued",
                       FitRow.cancel_requested.is_(False),
                       status="running", started_at=now, updated_at=now):
                session.commit()
                return ClaimedFit(fit_id)
            session.commit()
    return None


def unclaim(factory: sessionmaker[Session], fit_id: str) -> None:
    """Give a claimed fit back to the queue (it could not be submitted)."""
    with factory() as session:
        _update(session, FitRow.id == fit_id, FitRow.status == "running",
                status="queued", started_at=None)
        session.commit()


def request_shutdown(factory: sessionmaker[Session], fit_ids: Sequence[str]) -> None:
    """Ask running fits to stop because the server shuts down (they end failed, interrupted)."""
    with factory() as session:
        _update(session, FitRow.id.in_(list(fit_ids)), FitRow.status == "running",
                cancel_requested=True, cancel_reason="shutdown")
        session.commit()


def recover_interrupted(factory: sessionmaker[Session]) -> dict[str, int]:
    """Start-up: fits a previous server left ``running`` become failed (see the module
    docstring); queued fits whose cancel was asked become cancelled."""
    now = utcnow()
    with factory() as session:
        failed = _update(session, FitRow.status == "running", status="failed", finished_at=now,
                         updated_at=now, error=INTERRUPTED.format(why="crash or restart"))
        cancelled = _update(session, FitRow.status == "queued",
                            FitRow.cancel_requested.is_(True),
                            status="cancelled", finished_at=now, updated_at=now)
        session.commit()
    return {"failed": failed, "cancelled": cancelled}


# -- the worker's transitions -----------------------------------------------------------------

@dataclass
class FitJob:
    """What a worker reads to run a fit: the stored request, the engine's options and the runs
    (rows with their files; ``None`` for a run deleted since)."""

    id: str
    status: str
    request: dict[str, Any]
    options: dict[str, Any] | None
    run_ids: list[str]
    runs: dict[str, RunRow]


def start(factory: sessionmaker[Session], fit_id: str, *, worker_pid: int) -> FitJob | None:
    """The worker takes up a claimed fit: records where it runs and reads what it needs.

    Returns ``None`` for a fit that does not exist; a :class:`FitJob` whose ``status`` is not
    ``running`` is not the worker's to run.
    """
    with factory() as session:
        row = session.get(FitRow, fit_id)
        if row is None:
            return None
        job = FitJob(id=fit_id, status=row.status, request=dict(row.request),
                     options=dict(row.options) if row.options is not None else None,
                     run_ids=list(row.run_ids), runs={})
        if row.status != "running":
            return job
        _update(session, FitRow.id == fit_id, worker_pid=worker_pid, updated_at=utcnow())
        session.commit()
        job.runs = {r.id: r for r in session.scalars(select(RunRow).where(
            RunRow.id.in_(job.run_ids)))}
    return job


@dataclass(frozen=True)
class Progress:
    """What :func:`record_progress` found: whether the fit is still this worker's, and whether
    it is asked to stop (and why: ``user`` or ``shutdown``)."""

    running: bool
    cancel_requested: bool
    cancel_reason: str | None


def record_progress(factory: sessionmaker[Session], fit_id: str, *, fraction: float,
                    best_cost_rms_N: float | None, detail: dict[str, Any]) -> Progress:
    """Write a running fit's progress and read its cancel flag back."""
    with factory() as session:
        updated = _update(session, FitRow.id == fit_id, FitRow.status == "running",
                          progress=fraction, best_cost_rms_N=best_cost_rms_N,
                          progress_detail=detail, updated_at=utcnow())
        flag = session.execute(select(FitRow.cancel_requested, FitRow.cancel_reason)
                               .where(FitRow.id == fit_id)).first()
        session.commit()
    return Progress(running=updated == 1, cancel_requested=bool(flag and flag[0]),
                    cancel_reason=(flag[1] if flag else None))


def _finish(factory: sessionmaker[Session], fit_ids: Sequence[str], **values: Any) -> int:
    now = utcnow()
    values.setdefault("finished_at", now)
    values["updated_at"] = now
    with factory() as session:
        done = _update(session, FitRow.id.in_(list(fit_ids)), FitRow.status == "running",
                       **values)
        session.commit()
    return done


def finish_succeeded(factory: sessionmaker[Session], fit_id: str, *, report: dict[str, Any],
                     artifacts: list[str], best_cost_rms_N: float | None) -> bool:
    """Record a running fit's report; ``False`` if it was not running any more (the caller then
    drops its files)."""
    return _finish(factory, [fit_id], status="succeeded", progress=1.0, report=report,
                   artifacts=artifacts, best_cost_rms_N=best_cost_rms_N, error=None) == 1


def finish_failed(factory: sessionmaker[Session], fit_ids: str | Sequence[str],
                  error: str) -> int:
    """Fail running fit(s) with ``error``; returns how many were still running."""
    ids = [fit_ids] if isinstance(fit_ids, str) else list(fit_ids)
    return _finish(factory, ids, status="failed", error=error)


def finish_cancelled(factory: sessionmaker[Session], fit_id: str) -> bool:
    """A running fit stopped on its user's cancel request."""
    return _finish(factory, [fit_id], status="cancelled", error=None) == 1


# -- the client's cancel ----------------------------------------------------------------------

def cancel(factory: sessionmaker[Session], fit_id: str
           ) -> tuple[FitRow, Literal["cancelled", "cancelling"]]:
    """Cancel fit ``fit_id``: a queued fit is cancelled at once; a running one is asked to stop
    (its worker stops within a PSO iteration and records ``cancelled``).

    Raises
    ------
    NotFound
        No such fit.
    Conflict
        The fit already succeeded or failed.
    """
    with factory() as session:
        row = get(session, fit_id)
        now = utcnow()
        if row.status == "queued":
            done = _update(session, FitRow.id == fit_id, FitRow.status == "queued",
                           status="cancelled", cancel_requested=True, cancel_reason="user",
                           finished_at=now, updated_at=now)
            session.commit()
            session.refresh(row)
            if done:
                return row, "cancelled"
            # it started meanwhile: cancel it running
        if row.status == "running":
            _update(session, FitRow.id == fit_id, FitRow.status == "running",
                    cancel_requested=True, cancel_reason="user", updated_at=now)
            session.commit()
            session.refresh(row)
            return row, "cancelling"
        if row.status == "cancelled":
            return row, "cancelled"
        raise Conflict(f"fit {fit_id} already {row.status}; only a queued or running fit can be "
                       "cancelled", fit_status=row.status)
