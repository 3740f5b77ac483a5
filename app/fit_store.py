"""Fits at rest: every state change of a fit row, and the only SQL on the ``fits`` table.

A fit's life::

    create -> queued --claim--> running --finish_succeeded--> succeeded
                 ^  |              |------finish_failed-----> failed
                 |  |              |------finish_cancelled--> cancelled   (cancel flag set)
                 |  |              `--reap (lease expired)--> failed      (owner lost too often)
                 |  `--cancel--------------------------------> cancelled
                 `------ release (graceful shutdown), reap (lease expired, attempts left)

Each transition is one guarded ``UPDATE ... WHERE status = <expected>``, so whoever loses a race
(a cancel against a claim, two replicas' reapers) sees ``rowcount == 0`` and does nothing.

Leases (several servers, "replicas", on one job table; docs/replicas.md): a claim
(:func:`claim`, ``UPDATE ... WHERE id IN (SELECT ... FOR UPDATE SKIP LOCKED) RETURNING``) makes
the claiming replica the fit's ``owner`` until ``lease_until`` and increments ``attempt``. The
owner's heartbeat (:func:`renew`) pushes the lease forward. Every write from an execution
(:func:`start`, :func:`record_progress`, the ``finish_*`` functions, :func:`release`) carries
the attempt it was claimed with as a fencing token, ``WHERE attempt = <token>``: once a fit was
re-claimed, a stale execution (its owner presumed dead) changes nothing, and learns so from the
``False``/``running=False`` it gets back. Lease times are on the database's clock (PostgreSQL's
``now()``; SQLite serves one host, whose clock it is).

Units (a fit spread over a cluster, one unit per load case): when a fit is claimed its units
are written (:func:`plan_units`) under that claim; each unit's execution takes its unit up
(:func:`start_unit`, which counts the unit's own attempts, its fencing token), writes its
progress, which makes the fit's and renews the fit's lease (:func:`record_unit_progress`), and
stores its result (:func:`finish_unit`); the one that stores the last result gets them all and
assembles the report. Every unit write is fenced twice: by the fit's claim and by the unit's
attempt.

Recovery (:func:`reap`, run periodically by every replica): a running fit whose lease expired
goes back to ``queued`` while its owner was lost fewer than ``max_attempts`` times, then fails
with :data:`LOST`; a fit whose cancel was asked ends ``cancelled``. The limit is what keeps a fit
that kills its server (memory, a native crash) from killing servers forever. A replica's start-up
touches only what it provably owned (:func:`recover_at_start_up`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Literal

from sqlalchemy import and_, case, delete, func, literal, null, or_, select, update
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session, defer, sessionmaker

from app.errors import Conflict, IdempotencyKeyReused, NotFound, StoreUnavailable
from app.tables import (
    ACTIVE_STATUSES,
    FitFileRow,
    FitRow,
    FitRunRow,
    FitUnitRow,
    RunRow,
    UTCDateTime,
    new_id,
    utcnow,
)

__all__ = [
    "LOST",
    "ClaimedFit",
    "FitJob",
    "Progress",
    "active_fits_of_run",
    "cancel",
    "claim",
    "claim_next",
    "count_queued",
    "create",
    "find_by_idempotency_key",
    "expired_unit_claims",
    "extend_leases",
    "finish_cancelled",
    "finish_unit",
    "finish_failed",
    "finish_succeeded",
    "forget_run",
    "get",
    "list_fits",
    "plan_units",
    "reap",
    "record_progress",
    "record_unit_progress",
    "recover_at_start_up",
    "release",
    "renew",
    "renew_unit",
    "replay",
    "request_shutdown",
    "start",
    "start_unit",
    "unclaim",
    "unit_results",
    "units_of",
]

LOST = ("the fit was started {n} time(s) and each time the server running it was lost before "
        "it finished (killed, out of memory, or cut off from the database); it is not retried "
        "again. If it keeps happening, try fewer particles or runs, and see the servers' logs.")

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
    StoreUnavailable
        The database refused the write (unreachable, disk full, read-only).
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
        except OperationalError as exc:
            session.rollback()
            # Never a 202 for a fit that will not run.
            first = (str(exc.orig or exc).strip().splitlines() or ["?"])[0]
            raise StoreUnavailable(
                f"the fit could not be recorded: the database refused the write ({first[:200]}); "
                "nothing was queued. Retry when the database is reachable and has space (see "
                "GET /health)") from None
        except IntegrityError:
            session.rollback()
            existing = find_by_idempotency_key(session, idempotency_key) if idempotency_key \
                else None
            if existing is None:
                raise Conflict("a run of this fit was deleted while the fit was being created; "
                               "upload it again") from None
            return replay(existing, digest, idempotency_key)
    return row


# -- the database clock -----------------------------------------------------------------------

def _postgres(session: Session) -> bool:
    return session.get_bind().dialect.name == "postgresql"


def _db_now(session: Session) -> Any:
    """Now on the database's clock: PostgreSQL's ``now()``; SQLite is one host, whose clock is
    this process's."""
    if _postgres(session):
        return func.now()
    return literal(utcnow(), UTCDateTime())


def _lease_end(session: Session, lease_s: float) -> Any:
    if _postgres(session):
        return func.now() + func.make_interval(0, 0, 0, 0, 0, 0, float(lease_s))
    return literal(utcnow() + timedelta(seconds=lease_s), UTCDateTime())


def _expired(session: Session) -> Any:
    # No lease at all: left running by a server from before leases, presumed dead.
    return or_(FitRow.lease_until.is_(None), FitRow.lease_until < _db_now(session))


# -- the runner's transitions -----------------------------------------------------------------

@dataclass(frozen=True)
class ClaimedFit:
    """A fit a replica took to run: its id and the attempt (the fencing token of every write
    from this execution)."""

    id: str
    attempt: int


def _held(fit_id: str, attempt: int) -> tuple[Any, ...]:
    """The fencing guard: the fit is still running under this claim."""
    return (FitRow.id == fit_id, FitRow.status == "running", FitRow.attempt == attempt)


def claim(factory: sessionmaker[Session], owner: str, *, lease_s: float,
          limit: int = 1) -> list[ClaimedFit]:
    """Take up to ``limit`` of the oldest queued fits for ``owner`` (``queued`` -> ``running``,
    a lease of ``lease_s`` seconds, ``attempt + 1``).

    One statement, ``WITH picked AS (SELECT ... FOR UPDATE SKIP LOCKED) UPDATE ... WHERE id IN
    (SELECT id FROM picked) RETURNING``:
    on PostgreSQL two replicas claiming at once lock disjoint rows instead of waiting on each
    other, and never both take one fit (SQLite serialises writers, and ignores the lock clause).
    """
    if limit < 1:
        return []
    with factory() as session:
        # A CTE, not a plain sub-select: PostgreSQL may evaluate ``IN (SELECT ... LIMIT n)``
        # once per candidate row and so claim more than n; a locking CTE runs once.
        pick = (select(FitRow.id)
                .where(FitRow.status == "queued", FitRow.cancel_requested.is_(False))
                .order_by(FitRow.created_at, FitRow.id).limit(limit)
                .with_for_update(skip_locked=True)).cte("picked")
        now = utcnow()
        rows = session.execute(
            update(FitRow).where(FitRow.id.in_(select(pick.c.id)), FitRow.status == "queued")
            .values(status="running", owner=owner, attempt=FitRow.attempt + 1,
                    lease_until=_lease_end(session, lease_s), started_at=now, updated_at=now,
                    worker_pid=None)
            .returning(FitRow.id, FitRow.attempt, FitRow.created_at)
            .execution_options(synchronize_session=False)).all()
        session.commit()
    return [ClaimedFit(fid, attempt) for fid, attempt, _ in sorted(rows, key=lambda r: (r[2], r[0]))]


def claim_next(factory: sessionmaker[Session], owner: str, *,
               lease_s: float) -> ClaimedFit | None:
    """:func:`claim` of one fit, or ``None`` when none is queued."""
    claimed = claim(factory, owner, lease_s=lease_s, limit=1)
    return claimed[0] if claimed else None


def renew(factory: sessionmaker[Session], owner: str, claims: Sequence[ClaimedFit], *,
          lease_s: float) -> set[ClaimedFit]:
    """The heartbeat: extend ``owner``'s leases on ``claims``; returns those it still holds
    (a claim missing from the answer was reaped: its execution is stale)."""
    if not claims:
        return set()
    with factory() as session:
        rows = session.execute(
            update(FitRow).where(FitRow.owner == owner, FitRow.status == "running",
                                 or_(*(and_(FitRow.id == c.id, FitRow.attempt == c.attempt)
                                       for c in claims)))
            .values(lease_until=_lease_end(session, lease_s))
            .returning(FitRow.id, FitRow.attempt)
            .execution_options(synchronize_session=False)).all()
        session.commit()
    return {ClaimedFit(fid, attempt) for fid, attempt in rows}


def unclaim(factory: sessionmaker[Session], claimed: ClaimedFit) -> bool:
    """Give a claimed fit back to the queue (it could not be submitted)."""
    return release(factory, claimed.id, claimed.attempt)


def request_shutdown(factory: sessionmaker[Session], claims: Sequence[ClaimedFit]) -> None:
    """Ask running fits to stop because their server shuts down (they go back to the queue,
    :func:`release`); a cancel their user asked for stays what it is."""
    if not claims:
        return
    with factory() as session:
        _update(session, FitRow.status == "running", FitRow.cancel_requested.is_(False),
                or_(*(and_(FitRow.id == c.id, FitRow.attempt == c.attempt) for c in claims)),
                cancel_requested=True, cancel_reason="shutdown")
        session.commit()


def reap(factory: sessionmaker[Session], *, max_attempts: int,
         only_owner_gone: bool = False) -> dict[str, list[str]]:
    """Recover running fits whose lease expired (their owner presumed dead).

    A fit whose cancel its user asked ends ``cancelled``; one whose owner was now lost
    ``max_attempts`` times ends ``failed`` (:data:`LOST`); any other goes back to ``queued``
    for any replica to claim. ``only_owner_gone`` (start-up of the only server of a SQLite
    database): every running fit counts as expired, whatever its lease says, because no other
    process can hold it.

    Returns
    -------
    dict
        The fit ids ``requeued``, ``failed`` and ``cancelled``.
    """
    now = utcnow()
    with factory() as session:
        expired = (FitRow.status == "running",) if only_owner_gone else (
            FitRow.status == "running", _expired(session))
        released = dict(owner=None, lease_until=None, worker_pid=None, updated_at=now)

        def ids(*where: Any, **values: Any) -> list[str]:
            return list(session.scalars(
                update(FitRow).where(*expired, *where).values(**released, **values)
                .returning(FitRow.id).execution_options(synchronize_session=False)))

        out = {
            "cancelled": ids(FitRow.cancel_requested.is_(True), FitRow.cancel_reason == "user",
                             status="cancelled", finished_at=now),
            "failed": ids(FitRow.leases_lost + 1 >= max_attempts, status="failed",
                          finished_at=now, leases_lost=FitRow.leases_lost + 1,
                          error=LOST.format(n=max_attempts)),
            "requeued": ids(status="queued", leases_lost=FitRow.leases_lost + 1,
                            started_at=None, progress=0.0, best_cost_rms_N=None,
                            progress_detail=None, cancel_requested=False, cancel_reason=None),
        }
        session.commit()
    return out


def expired_unit_claims(factory: sessionmaker[Session]) -> list[ClaimedFit]:
    """Running fits spread over a cluster (with unit rows of their claim) whose lease expired
    and whose cancel nobody asked: those whose units may still be queued on the cluster."""
    with factory() as session:
        has_units = select(FitUnitRow.fit_id).where(FitUnitRow.fit_id == FitRow.id,
                                                    FitUnitRow.fit_attempt == FitRow.attempt)
        rows = session.execute(select(FitRow.id, FitRow.attempt).where(
            FitRow.status == "running", _expired(session), FitRow.cancel_requested.is_(False),
            has_units.exists())).all()
    return [ClaimedFit(fid, attempt) for fid, attempt in rows]


def extend_leases(factory: sessionmaker[Session], claims: Sequence[ClaimedFit], *,
                  lease_s: float) -> list[str]:
    """Extend the leases of ``claims`` whoever owns them (their units are known to be queued
    on the cluster: the fit is not lost); returns the fit ids extended."""
    if not claims:
        return []
    with factory() as session:
        ids = list(session.scalars(
            update(FitRow).where(FitRow.status == "running", FitRow.cancel_requested.is_(False),
                                 or_(*(and_(FitRow.id == c.id, FitRow.attempt == c.attempt)
                                       for c in claims)))
            .values(lease_until=_lease_end(session, lease_s))
            .returning(FitRow.id).execution_options(synchronize_session=False)))
        session.commit()
    return ids


def recover_at_start_up(factory: sessionmaker[Session], *, sole_server: bool,
                        max_attempts: int) -> dict[str, list[str]]:
    """Start-up: touch only what this server provably owned.

    A new process owns no lease, so with other replicas possible (``sole_server=False``,
    PostgreSQL) no running fit is touched: the reapers recover those whose lease expires. The
    only server of a SQLite database (it holds the database's lock, so the process that ran
    any running fit is gone) reaps them at once (:func:`reap` with ``only_owner_gone``).
    """
    out = reap(factory, max_attempts=max_attempts, only_owner_gone=sole_server) if sole_server \
        else {"requeued": [], "failed": [], "cancelled": []}
    with factory() as session:
        # A queued fit with its cancel flag set is cancelled whoever looks; no lease is involved.
        out["cancelled"] += list(session.scalars(
            update(FitRow).where(FitRow.status == "queued", FitRow.cancel_requested.is_(True))
            .values(status="cancelled", finished_at=utcnow(), updated_at=utcnow())
            .returning(FitRow.id).execution_options(synchronize_session=False)))
        session.commit()
    return out


# -- the worker's transitions (each fenced by the claim's attempt) ----------------------------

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
    attempt: int = 0
    started_at: datetime | None = None


def start(factory: sessionmaker[Session], fit_id: str, attempt: int, *,
          worker_pid: int | None) -> FitJob | None:
    """The worker takes up claim ``attempt`` of a fit: records where it runs and reads what it
    needs.

    Returns ``None`` for a fit that does not exist; a :class:`FitJob` whose ``status`` is not
    ``running`` (or whose ``attempt`` is another) is not the worker's to run.
    """
    with factory() as session:
        row = session.get(FitRow, fit_id)
        if row is None:
            return None
        job = FitJob(id=fit_id, status=row.status, request=dict(row.request),
                     options=dict(row.options) if row.options is not None else None,
                     run_ids=list(row.run_ids), runs={}, attempt=row.attempt)
        if not _update(session, *_held(fit_id, attempt), worker_pid=worker_pid,
                       updated_at=utcnow()):
            session.rollback()
            job.status = "stale" if job.status == "running" else job.status
            return job
        session.commit()
        job.runs = {r.id: r for r in session.scalars(select(RunRow).where(
            RunRow.id.in_(job.run_ids)))}
    return job


@dataclass(frozen=True)
class Progress:
    """What :func:`record_progress` found: whether the fit is still this execution's, and
    whether it is asked to stop (and why: ``user`` or ``shutdown``)."""

    running: bool
    cancel_requested: bool
    cancel_reason: str | None


def record_progress(factory: sessionmaker[Session], fit_id: str, attempt: int, *,
                    fraction: float, best_cost_rms_N: float | None,
                    detail: dict[str, Any]) -> Progress:
    """Write a running fit's progress and read its cancel flag back."""
    with factory() as session:
        updated = _update(session, *_held(fit_id, attempt),
                          progress=fraction, best_cost_rms_N=best_cost_rms_N,
                          progress_detail=detail, updated_at=utcnow())
        flag = session.execute(select(FitRow.cancel_requested, FitRow.cancel_reason)
                               .where(FitRow.id == fit_id)).first()
        session.commit()
    return Progress(running=updated == 1, cancel_requested=bool(flag and flag[0]),
                    cancel_reason=(flag[1] if flag else None))


def _finish(factory: sessionmaker[Session], claims: Sequence[tuple[str, int]],
            publish: Callable[[], None] | None = None,
            files: dict[str, tuple[str, int]] | None = None, **values: Any) -> int:
    now = utcnow()
    values.setdefault("finished_at", now)
    values.update(updated_at=now, owner=None, lease_until=None)
    with factory() as session:
        done = 0
        ended = []
        for fit_id, attempt in claims:
            if _update(session, *_held(fit_id, attempt), **values):
                done += 1
                ended.append(fit_id)
        if ended:
            # A cluster fit's unit results served only to assemble its report.
            session.execute(update(FitUnitRow).where(FitUnitRow.fit_id.in_(ended))
                            .values(result=null()).execution_options(synchronize_session=False))
        if ended and files is not None:
            # What every read of the fit's files in the store is checked against.
            session.execute(delete(FitFileRow).where(FitFileRow.fit_id.in_(ended)))
            session.add_all([FitFileRow(fit_id=fit_id, path=path, sha256=sha, size_bytes=size)
                             for fit_id in ended for path, (sha, size) in files.items()])
            session.flush()
        if done and publish is not None:
            # Between the fenced UPDATE and its commit the row is locked (SQLite: the whole
            # database), so only the execution that holds the claim puts its files in place.
            try:
                publish()
            except BaseException:
                session.rollback()
                raise
        session.commit()
    return done


def finish_succeeded(factory: sessionmaker[Session], fit_id: str, attempt: int, *,
                     report: dict[str, Any], artifacts: list[str],
                     best_cost_rms_N: float | None,
                     publish: Callable[[], None] | None = None,
                     files: dict[str, tuple[str, int]] | None = None) -> bool:
    """Record a running fit's report; ``False`` if the claim is not this execution's any more
    (then ``publish``, which puts the report's files in place, is not called). ``files``:
    ``path -> (sha256, size)`` of the files ``publish`` puts in the store."""
    return _finish(factory, [(fit_id, attempt)], publish, files, status="succeeded", progress=1.0,
                   report=report, artifacts=artifacts, best_cost_rms_N=best_cost_rms_N,
                   error=None) == 1


def finish_failed(factory: sessionmaker[Session], claims: ClaimedFit | Sequence[ClaimedFit],
                  error: str) -> int:
    """Fail running fit(s) with ``error``; returns how many were still held by these claims."""
    items = [claims] if isinstance(claims, ClaimedFit) else list(claims)
    return _finish(factory, [(c.id, c.attempt) for c in items], status="failed", error=error)


def finish_cancelled(factory: sessionmaker[Session], fit_id: str, attempt: int) -> bool:
    """A running fit stopped on its user's cancel request."""
    return _finish(factory, [(fit_id, attempt)], status="cancelled", error=None) == 1


def release(factory: sessionmaker[Session], fit_id: str, attempt: int) -> bool:
    """Give a running fit back to the queue (its server shuts down, or could not start it):
    nothing of it is kept, and no lost owner is counted."""
    with factory() as session:
        done = _update(session, *_held(fit_id, attempt), status="queued", owner=None,
                       lease_until=None, worker_pid=None, started_at=None, progress=0.0,
                       best_cost_rms_N=None, progress_detail=None, cancel_requested=False,
                       cancel_reason=None, updated_at=utcnow())
        session.commit()
    return done == 1


# -- units of a fit spread over a cluster ----------------------------------------------------

def plan_units(factory: sessionmaker[Session], fit_id: str, attempt: int,
               units: Sequence[tuple[float, float | None] | tuple[float, float | None, list[str]]]
               ) -> list[int] | None:
    """Write the units of claim ``attempt`` of a running fit, each ``(weight, budget_s[,
    run_ids])`` in load-case order; returns the units to run, or ``None`` if the claim is not
    held.

    Units an earlier claim of the fit finished are kept with their results (a fit's load case
    with the same runs, options and seed gives the same result), so a fit taken up again after
    its server was lost runs only what was not done; the others are written anew.
    """
    now = utcnow()
    with factory() as session:
        if not _update(session, *_held(fit_id, attempt), updated_at=now):
            session.rollback()
            return None
        old = {u.unit: u for u in units_of(session, fit_id)}
        reuse = len(old) == len(units) and all(
            old[i].weight == float(u[0]) for i, u in enumerate(units))
        keep = {i for i, u in old.items() if reuse and u.status == "done" and u.result is not None}
        session.execute(delete(FitUnitRow).where(FitUnitRow.fit_id == fit_id,
                                                 FitUnitRow.unit.not_in(keep)))
        if keep:
            session.execute(update(FitUnitRow).where(FitUnitRow.fit_id == fit_id)
                            .values(fit_attempt=attempt, updated_at=now)
                            .execution_options(synchronize_session=False))
        session.add_all([FitUnitRow(fit_id=fit_id, unit=i, fit_attempt=attempt, status="queued",
                                    attempt=0, weight=float(u[0]), progress=0.0, budget_s=u[1],
                                    run_ids=list(u[2]) if len(u) > 2 else None, updated_at=now)
                         for i, u in enumerate(units) if i not in keep])
        session.commit()
    todo = [i for i in range(len(units)) if i not in keep]
    # All done (the last one's execution died assembling): one unit assembles the report.
    return todo or [len(units) - 1]


def units_of(session: Session, fit_id: str) -> list[FitUnitRow]:
    """The unit rows of a fit, in load-case order (none for a fit the local pool ran)."""
    return list(session.scalars(select(FitUnitRow).where(FitUnitRow.fit_id == fit_id)
                                .order_by(FitUnitRow.unit)))


@dataclass(frozen=True)
class StartedUnit:
    """What :func:`start_unit` found: the fit (``job``), the unit's fencing token and time
    budget, and whether the unit's result is already stored (its execution died assembling)."""

    job: FitJob
    token: int
    budget_s: float | None
    done: bool
    cancel_requested: bool
    run_ids: list[str] | None = None
    """The runs of the unit's load case (``None``: every run of the fit)."""
    n_units: int = 1


def _unit_held(fit_id: str, attempt: int, unit: int, token: int) -> tuple[Any, ...]:
    return (FitUnitRow.fit_id == fit_id, FitUnitRow.unit == unit,
            FitUnitRow.fit_attempt == attempt, FitUnitRow.attempt == token)


def _lock_fit(session: Session, fit_id: str, attempt: int) -> FitRow | None:
    """The fit's row, locked until commit (PostgreSQL; SQLite serialises writers), if claim
    ``attempt`` still holds it."""
    return session.scalar(select(FitRow).where(*_held(fit_id, attempt))
                          .with_for_update().execution_options(populate_existing=True))


def start_unit(factory: sessionmaker[Session], fit_id: str, attempt: int, unit: int, *,
               worker: str, lease_s: float) -> StartedUnit | None:
    """An execution takes up ``unit`` of claim ``attempt`` of a fit: a new unit attempt, where
    it runs, the fit's lease renewed; ``None`` when the claim or the unit is not (any more)
    there to run."""
    now = utcnow()
    with factory() as session:
        row = _lock_fit(session, fit_id, attempt)
        if row is None:
            session.rollback()
            return None
        picked = session.execute(
            update(FitUnitRow).where(FitUnitRow.fit_id == fit_id, FitUnitRow.unit == unit,
                                     FitUnitRow.fit_attempt == attempt)
            .values(attempt=FitUnitRow.attempt + 1, worker=worker[:255], updated_at=now,
                    status=case((FitUnitRow.status == "done", "done"), else_="running"))
            .returning(FitUnitRow.attempt, FitUnitRow.budget_s, FitUnitRow.status,
                       FitUnitRow.run_ids)
            .execution_options(synchronize_session=False)).first()
        if picked is None:
            session.rollback()
            return None
        _update(session, *_held(fit_id, attempt), lease_until=_lease_end(session, lease_s),
                updated_at=now)
        job = FitJob(id=fit_id, status=row.status, request=dict(row.request),
                     options=dict(row.options) if row.options is not None else None,
                     run_ids=list(row.run_ids), runs={}, attempt=row.attempt,
                     started_at=row.started_at)
        cancel_requested = bool(row.cancel_requested)
        n_units = int(session.scalar(select(func.count()).select_from(FitUnitRow).where(
            FitUnitRow.fit_id == fit_id, FitUnitRow.fit_attempt == attempt)) or 1)
        session.commit()
        job.runs = {r.id: r for r in session.scalars(select(RunRow).where(
            RunRow.id.in_(job.run_ids)))}
    token, budget, status, run_ids = picked
    return StartedUnit(job, int(token), budget, status == "done", cancel_requested,
                       list(run_ids) if run_ids is not None else None, n_units)


def record_unit_progress(factory: sessionmaker[Session], fit_id: str, attempt: int, unit: int,
                         token: int, *, fraction: float, best_cost_rms_N: float | None,
                         detail: dict[str, Any], lease_s: float) -> Progress:
    """A unit's progress: its own, the fit's (the units' weighted mean, never lower than
    before), and the fit's lease renewed, since the cluster runs the fit whether or not the
    server that claimed it lives; reads the fit's cancel flag back."""
    now = utcnow()
    with factory() as session:
        mine = session.execute(
            update(FitUnitRow).where(*_unit_held(fit_id, attempt, unit, token),
                                     FitUnitRow.status == "running")
            .values(progress=fraction, updated_at=now)
            .execution_options(synchronize_session=False)).rowcount
        held = 0
        if mine:
            total = session.execute(
                select(func.sum(FitUnitRow.weight * FitUnitRow.progress), func.sum(FitUnitRow.weight))
                .where(FitUnitRow.fit_id == fit_id, FitUnitRow.fit_attempt == attempt)).first()
            overall = float(total[0] or 0.0) / float(total[1]) if total and total[1] else fraction
            held = _update(session, *_held(fit_id, attempt),
                           lease_until=_lease_end(session, lease_s), updated_at=now)
            if held:
                _update(session, *_held(fit_id, attempt), FitRow.progress < overall,
                        progress=overall, best_cost_rms_N=best_cost_rms_N, progress_detail=detail)
        flag = session.execute(select(FitRow.cancel_requested, FitRow.cancel_reason)
                               .where(FitRow.id == fit_id)).first()
        session.commit()
    return Progress(running=bool(mine and held), cancel_requested=bool(flag and flag[0]),
                    cancel_reason=(flag[1] if flag else None))


def renew_unit(factory: sessionmaker[Session], fit_id: str, attempt: int, unit: int, token: int,
               *, lease_s: float) -> bool:
    """A running unit's heartbeat: push its fit's lease forward (between progress writes: a
    polish or the work between swarms can outlast a lease); ``False`` when the claim or the
    unit attempt is not this execution's any more."""
    with factory() as session:
        # (A unit's result stored, its execution may be assembling the report.)
        mine = session.scalar(select(func.count()).select_from(FitUnitRow).where(
            *_unit_held(fit_id, attempt, unit, token)))
        held = _update(session, *_held(fit_id, attempt),
                       lease_until=_lease_end(session, lease_s)) if mine else 0
        session.commit()
    return bool(held)


def finish_unit(factory: sessionmaker[Session], fit_id: str, attempt: int, unit: int, token: int,
                result: dict[str, Any], *, lease_s: float | None = None
                ) -> list[dict[str, Any]] | None:
    """Store a unit's result. Returns every unit's result (load-case order) when this was the
    last one missing, so its caller assembles the report; ``[]`` while others are missing;
    ``None`` when the claim or the unit attempt is not this execution's any more.

    The fit's row is locked while the result is stored and the others counted, so exactly one
    execution sees the set complete.
    """
    with factory() as session:
        if _lock_fit(session, fit_id, attempt) is None:
            session.rollback()
            return None
        stored = session.execute(
            update(FitUnitRow).where(*_unit_held(fit_id, attempt, unit, token))
            .values(status="done", progress=1.0, result=result, updated_at=utcnow())
            .execution_options(synchronize_session=False)).rowcount
        if not stored:
            session.rollback()
            return None
        if lease_s is not None:
            _update(session, *_held(fit_id, attempt), lease_until=_lease_end(session, lease_s))
        out = _complete(session, fit_id, attempt)
        session.commit()
    return out


def unit_results(factory: sessionmaker[Session], fit_id: str, attempt: int
                 ) -> list[dict[str, Any]] | None:
    """Every unit's result when all are stored and claim ``attempt`` still holds the fit (an
    execution that died assembling is started again with its result stored); ``[]`` while some
    are missing, ``None`` when the claim is gone."""
    with factory() as session:
        if _lock_fit(session, fit_id, attempt) is None:
            session.rollback()
            return None
        out = _complete(session, fit_id, attempt)
        session.commit()
    return out


def _complete(session: Session, fit_id: str, attempt: int) -> list[dict[str, Any]]:
    rows = session.execute(select(FitUnitRow.status, FitUnitRow.result)
                           .where(FitUnitRow.fit_id == fit_id, FitUnitRow.fit_attempt == attempt)
                           .order_by(FitUnitRow.unit)).all()
    if not rows or any(status != "done" for status, _ in rows):
        return []
    return [dict(result) for _, result in rows]


# -- the client's cancel ----------------------------------------------------------------------

def _cancel_unstarted(session: Session, fit_id: str, now: datetime) -> bool:
    """Cancel at once a running cluster fit none of whose units has started (all wait in the
    scheduler's queue, or are done): no execution is there to see the flag. The fit's row is
    locked meanwhile, as :func:`start_unit` locks it, so a unit starting now either finds the
    fit cancelled or is seen running here."""
    row = session.scalar(select(FitRow).where(FitRow.id == fit_id, FitRow.status == "running")
                         .with_for_update().execution_options(populate_existing=True))
    if row is None:
        return False
    states = list(session.scalars(select(FitUnitRow.status).where(
        FitUnitRow.fit_id == fit_id, FitUnitRow.fit_attempt == row.attempt)))
    if not states or "running" in states:
        return False
    done = _update(session, *_held(fit_id, row.attempt), status="cancelled",
                   cancel_requested=True, cancel_reason="user", owner=None, lease_until=None,
                   finished_at=now, updated_at=now)
    session.execute(update(FitUnitRow).where(FitUnitRow.fit_id == fit_id).values(result=null())
                    .execution_options(synchronize_session=False))
    return bool(done)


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
            if _cancel_unstarted(session, fit_id, now):
                session.commit()
                session.refresh(row)
                return row, "cancelled"
            _update(session, FitRow.id == fit_id, FitRow.status == "running",
                    cancel_requested=True, cancel_reason="user", updated_at=now)
            session.commit()
            session.refresh(row)
            return row, "cancelling"
        if row.status == "cancelled":
            return row, "cancelled"
        raise Conflict(f"fit {fit_id} already {row.status}; only a queued or running fit can be "
                       "cancelled", fit_status=row.status)
