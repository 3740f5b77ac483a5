"""The runner in the server process: claims queued fits, holds their leases, hands them to an
executor, and reaps the leases of dead servers.

The job table is the truth, shared by every server ("replica") on the database. :class:`JobRunner`
(owned by the app's lifespan) runs two tasks:

- the dispatcher: while the executor has room, it claims the oldest ``queued`` fits for this
  replica (:func:`app.fit_store.claim`, a lease of ``lease_s``) and submits each as a
  :class:`~app.executors.WorkUnit` carrying the claim's attempt; the worker writes the fit's
  outcome itself (:mod:`app.worker`). The runner records only what the worker cannot: its
  process died, or the executor could not start it.
- the heartbeat, every ``heartbeat_s``: renews this replica's leases
  (:func:`app.fit_store.renew`) and reaps expired ones, of any replica
  (:func:`app.fit_store.reap`, on the database's clock): a dead server's fits go back to the
  queue and another replica finishes them, up to ``max_attempts``.

The database failing (unreachable, disk full) makes both back off with a growing pause, logging
once when it starts failing and once when it works again rather than on every retry.

On a graceful shutdown running fits are asked to stop (cancel reason ``shutdown``) and go back
to the queue (:func:`app.fit_store.release`), for another replica or the next start; a detached
executor's fits (a cluster's, :mod:`app.executors.dask`) are left running there, since their
units record their outcome and renew their lease themselves.

An executor that is not ready (:meth:`~app.executors.Executor.ready`: no workers, versions that
differ) is not given work: fits stay queued, and the reason is logged once and shown by
``GET /health``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app import fit_store
from app.executors import ClusterLost, Executor, ExecutorUnavailable, UnitLost, WorkUnit
from app.fit_store import ClaimedFit

__all__ = ["JobRunner", "replica_name"]

log = logging.getLogger("hitchfit.jobs")


def replica_name() -> str:
    """A name for this server process that no other replica, past or present, has."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class _Backoff:
    """A growing pause after database errors, logged once per change of state."""

    def __init__(self, what: str, base_s: float, cap_s: float = 30.0):
        self.what = what
        self.base_s = base_s
        self.cap_s = cap_s
        self.failures = 0

    def ok(self) -> float:
        if self.failures:
            log.warning("%s works again after %d failed attempt(s)", self.what, self.failures)
        self.failures = 0
        return self.base_s

    def failed(self, exc: BaseException) -> float:
        self.failures += 1
        if self.failures == 1:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            log.error("%s failed (%s: %s); retrying with a growing pause, quietly until it "
                      "works again", self.what, type(exc).__name__, first[:300])
        return min(self.cap_s, self.base_s * 2.0 ** self.failures)


class JobRunner:
    """Claims queued fits and runs them on ``executor``; see the module docstring."""

    def __init__(self, factory: sessionmaker[Session], executor: Executor,
                 *, owner: str | None = None, lease_s: float = 30.0, heartbeat_s: float = 5.0,
                 max_attempts: int = 3, poll_interval_s: float = 1.0,
                 shutdown_grace_s: float = 10.0,
                 sweep: Callable[[], Any] | None = None, sweep_interval_s: float = 3600.0):
        self.factory = factory
        self.executor = executor
        self.owner = owner or replica_name()
        self.lease_s = lease_s
        self.heartbeat_s = heartbeat_s
        self.max_attempts = max_attempts
        self.poll_interval_s = poll_interval_s
        self.shutdown_grace_s = shutdown_grace_s
        self.sweep = sweep
        self.sweep_interval_s = sweep_interval_s
        # Every claim this replica holds (the heartbeat renews them all), with its future once
        # submitted: submitting can take seconds (a pool's first processes start), longer than
        # a short lease.
        self._inflight: dict[ClaimedFit, Future | None] = {}
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._tasks: list[asyncio.Task] = []
        self._state = "stopped"
        self._failures = 0
        self._retry_at = 0.0
        self._dispatching = threading.Lock()
        self._beating = threading.Lock()
        self._dispatch_backoff = _Backoff("job dispatch (database)", poll_interval_s)
        self._heartbeat_backoff = _Backoff("lease heartbeat (database)", heartbeat_s)
        self._next_sweep = time.monotonic() + sweep_interval_s
        self._not_ready: str | None = None

    @property
    def detached(self) -> bool:
        return bool(getattr(self.executor, "detached", False))

    @property
    def workers(self) -> int:
        return self.executor.capacity

    # lifecycle
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        # Off the event loop: starting may wait for processes or a cluster's scheduler.
        await asyncio.to_thread(self.executor.start)
        self._state = "ok"
        self._tasks = [asyncio.create_task(self._dispatch_loop(), name="hitchfit-dispatcher"),
                       asyncio.create_task(self._heartbeat_loop(), name="hitchfit-heartbeat")]

    async def stop(self) -> None:
        self._state = "stopping"
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        await asyncio.to_thread(self._shutdown)
        self._state = "stopped"

    def _shutdown(self) -> None:
        # A dispatch pass or a heartbeat may still be running in its thread (cancelling the
        # task does not stop it): let it finish before the executor and the database go away.
        with self._dispatching, self._beating:
            pass
        with self._lock:
            inflight = {c: f for c, f in self._inflight.items() if f is not None}
        if self.detached:
            # The units run on without this server and record their fits themselves.
            self.executor.shutdown(terminate=False)
            return
        if inflight:
            with contextlib.suppress(SQLAlchemyError):
                fit_store.request_shutdown(self.factory, list(inflight))
            concurrent.futures.wait(list(inflight.values()), timeout=self.shutdown_grace_s)
        # Fits that ignored the cancel flag past the grace period are stopped.
        self.executor.shutdown(terminate=any(not f.done() for f in inflight.values()))
        # Fenced: a fit whose worker recorded its outcome (or gave it back) is not touched.
        for claimed in inflight:
            self._release(claimed)

    def _release(self, claimed: ClaimedFit) -> None:
        try:
            fit_store.release(self.factory, claimed.id, claimed.attempt)
        except SQLAlchemyError:
            # Its lease expires and a reaper re-queues it.
            log.warning("could not give fit %s back to the queue; its lease will expire",
                        claimed.id)

    # dispatch
    def wake(self) -> None:
        """Look for queued work now (callable from any thread)."""
        if self._loop is not None and self._wake is not None:
            with contextlib.suppress(RuntimeError):
                self._loop.call_soon_threadsafe(self._wake.set)

    async def _dispatch_loop(self) -> None:
        assert self._wake is not None
        while True:
            try:
                await asyncio.to_thread(self._dispatch_once)
                pause = self._dispatch_backoff.ok()
            except SQLAlchemyError as exc:
                pause = self._dispatch_backoff.failed(exc)
            except Exception:
                log.exception("job dispatch failed; retrying")
                pause = self.poll_interval_s
            if self._dispatch_backoff.failures:
                await asyncio.sleep(pause)  # a wake-up must not turn the backoff into a spin
            else:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), timeout=pause)
            self._wake.clear()

    def _dispatch_once(self) -> None:
        with self._dispatching:
            if self._state in ("ok", "broken"):
                self._dispatch_locked()

    def _dispatch_locked(self) -> None:
        if self._state == "broken":
            if time.monotonic() < self._retry_at:
                return
            log.warning("worker pool broken; starting a new one")
            self.executor.restart()
            self._state = "ok"
        with self._lock:
            room = self.executor.capacity - len(self._inflight)
        if room < 1 or not self._ready():
            return
        with self._lock:
            claims = fit_store.claim(self.factory, self.owner, lease_s=self.lease_s, limit=room)
            self._inflight.update(dict.fromkeys(claims))
        for claimed in claims:
            if self._state != "ok":
                self._forget(claimed)
                self._release(claimed)
                continue
            try:
                fut = self.executor.submit(WorkUnit(claimed.id, claimed.attempt))
            except ExecutorUnavailable as exc:
                self._forget(claimed)
                self._submit_failed(claimed, exc)
                continue
            self._failures = 0
            with self._lock:
                self._inflight[claimed] = fut
            fut.add_done_callback(lambda f, c=claimed: self._done(c, f))

    def _ready(self) -> bool:
        ready = getattr(self.executor, "ready", None)
        why = ready() if ready is not None else None
        if why != self._not_ready:
            if why is None:
                log.warning("%s is ready again; dispatching queued fits", self.executor.where())
            else:
                log.error("not dispatching fits: %s", why)
            self._not_ready = why
        return why is None

    def _forget(self, claimed: ClaimedFit) -> None:
        with self._lock:
            self._inflight.pop(claimed, None)

    def _submit_failed(self, claimed: ClaimedFit, exc: BaseException) -> None:
        """The executor cannot take work: retry later with a growing pause, give up after a
        few."""
        self._state = "broken"
        self._failures += 1
        self._retry_at = time.monotonic() + min(30.0, 2.0 ** self._failures)
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if self._failures >= 3:
            log.error("worker pool cannot start (%s); fit %s failed", first_line, claimed.id)
            fit_store.finish_failed(self.factory, claimed, "the fit could not start: the worker "
                                    f"processes cannot be started ({first_line}); see the "
                                    "server log")
            return
        log.warning("could not submit fit %s (%s); it stays queued", claimed.id, first_line)
        fit_store.unclaim(self.factory, claimed)

    def _done(self, claimed: ClaimedFit, fut: Future) -> None:
        with self._lock:
            self._inflight.pop(claimed, None)
        if self._state in ("stopping", "stopped") and (
                self.detached or fut.cancelled() or self.executor.broken(fut.exception())):
            return  # stopped by the shutdown, which gives the fit back to the queue
        exc = RuntimeError("the server shut down before the fit started") if fut.cancelled() \
            else fut.exception()
        if isinstance(exc, ClusterLost):
            # The units' fate is unknown (the scheduler keeps nothing): run the fit again.
            if self._state == "ok":
                self._state = "broken"
            log.error("fit %s goes back to the queue: %s", claimed.id, exc)
            self._release(claimed)
            self.wake()
            return
        if exc is not None:
            if isinstance(exc, UnitLost):
                why = str(exc)
            elif self.executor.broken(exc):
                if self._state == "ok":
                    self._state = "broken"
                why = ("its worker process died (out of memory or killed?); try fewer particles "
                       "or runs")
            else:
                why = f"{type(exc).__name__}: {exc}"
            log.error("fit %s did not finish: %s", claimed.id, why)
            try:
                fit_store.finish_failed(self.factory, claimed, f"the fit failed: {why}")
            except Exception:
                log.exception("could not record the failure of fit %s", claimed.id)
        self.wake()

    # leases
    async def _heartbeat_loop(self) -> None:
        while True:
            try:
                await asyncio.to_thread(self._heartbeat_once)
                pause = self._heartbeat_backoff.ok()
            except SQLAlchemyError as exc:
                pause = self._heartbeat_backoff.failed(exc)
            except Exception:
                log.exception("lease heartbeat failed; retrying")
                pause = self.heartbeat_s
            await asyncio.sleep(pause)

    def _heartbeat_once(self) -> None:
        with self._beating:
            if self._state in ("ok", "broken"):
                self.heartbeat()

    def heartbeat(self) -> None:
        """Renew this replica's leases, reap expired ones (any replica's), and now and then
        sweep the data directory of abandoned temporary files."""
        with self._lock:
            mine = list(self._inflight)
        held = fit_store.renew(self.factory, self.owner, mine, lease_s=self.lease_s)
        for lost in set(mine) - held:
            if lost in self._inflight:
                # Its worker learns on its next fenced write and stops; nothing it writes counts.
                log.warning("lost the lease on fit %s (attempt %d): another replica took it",
                            lost.id, lost.attempt)
        live = getattr(self.executor, "live", None)
        if live is not None:
            # A cluster fit whose server died while its units wait in the scheduler's queue
            # is not lost: they run (renewing the lease) and record it. Keep it from the reaper.
            expired = fit_store.expired_unit_claims(self.factory)
            kept = fit_store.extend_leases(self.factory, list(live(expired)),
                                           lease_s=self.lease_s) if expired else []
            if kept:
                log.info("fit(s) %s: their server stopped renewing their leases, but their "
                         "units are queued on the cluster; kept running", ", ".join(kept))
        reaped = fit_store.reap(self.factory, max_attempts=self.max_attempts)
        for what, ids in reaped.items():
            if ids:
                log.warning("fit(s) %s: their server stopped renewing its lease; %s", ", ".join(ids),
                            {"requeued": "queued again", "failed": "failed (attempts used up)",
                             "cancelled": "cancelled as asked"}[what])
        if reaped["requeued"]:
            self.wake()
        if self.sweep is not None and time.monotonic() >= self._next_sweep:
            self._next_sweep = time.monotonic() + self.sweep_interval_s
            self.sweep()

    # status
    def status(self) -> dict[str, Any]:
        with self._lock:
            running = len(self._inflight)
        queued = fit_store.count_queued(self.factory)
        pool = self._state if self._state in ("ok", "broken") else "stopped"
        return {"ok": pool == "ok" and self._not_ready is None,
                "configured": self.executor.capacity, "running": running, "queued": queued,
                "pool": pool}

    def executor_status(self) -> dict[str, Any]:
        """Where fits run, for ``GET /health``."""
        describe = getattr(self.executor, "describe", None)
        if describe is not None:
            return describe()
        from app.executors.dask import versions

        return {"backend": "local", "scheduler": None, "workers": self.executor.capacity,
                "worker_addresses": [], "versions": versions(), "worker_versions": {},
                "ok": self._state == "ok", "error": None}
