"""The runner in the server process: claims queued fits and hands them to an executor.

The job table is the truth. :class:`JobRunner` (owned by the app's lifespan) runs a dispatcher
task that, while the executor has room, claims the oldest ``queued`` fit
(:func:`app.fit_store.claim_next`, an atomic ``UPDATE ... WHERE status = 'queued'``) and submits
it as a :class:`~app.executors.WorkUnit`; the worker writes the fit's outcome itself
(:mod:`app.worker`). The runner records only what the worker cannot: its process died, or the
executor could not start it.

On a graceful shutdown running fits are cancelled with reason ``shutdown`` and end ``failed``
with the "interrupted" message (:data:`app.fit_store.INTERRUPTED`); crash recovery at start-up is
:mod:`app.startup`'s.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
import time
from concurrent.futures import Future
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app import fit_store
from app.executors import Executor, ExecutorUnavailable, WorkUnit

__all__ = ["JobRunner"]

log = logging.getLogger("hitchfit.jobs")


class JobRunner:
    """Claims queued fits and runs them on ``executor``; see the module docstring."""

    def __init__(self, factory: sessionmaker[Session], executor: Executor,
                 *, poll_interval_s: float = 1.0, shutdown_grace_s: float = 10.0):
        self.factory = factory
        self.executor = executor
        self.poll_interval_s = poll_interval_s
        self.shutdown_grace_s = shutdown_grace_s
        self._inflight: dict[str, Future] = {}
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._state = "stopped"
        self._failures = 0
        self._retry_at = 0.0
        self._dispatching = threading.Lock()

    @property
    def workers(self) -> int:
        return self.executor.capacity

    # lifecycle
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self.executor.start()
        self._state = "ok"
        self._task = asyncio.create_task(self._dispatch_loop(), name="hitchfit-dispatcher")

    async def stop(self) -> None:
        self._state = "stopping"
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await asyncio.to_thread(self._shutdown)
        self._state = "stopped"

    def _shutdown(self) -> None:
        # A dispatch pass may still be running in its thread (cancelling the task does not stop
        # it): let it finish before the executor and the database go away.
        with self._dispatching:
            pass
        with self._lock:
            inflight = dict(self._inflight)
        if inflight:
            fit_store.request_shutdown(self.factory, list(inflight))
            concurrent.futures.wait(list(inflight.values()), timeout=self.shutdown_grace_s)
        # Fits that ignored the cancel flag past the grace period are stopped.
        self.executor.shutdown(terminate=any(not f.done() for f in inflight.values()))
        leftovers = [jid for jid, fut in inflight.items() if not fut.done()]
        if leftovers:
            fit_store.finish_failed(self.factory, leftovers,
                                    fit_store.INTERRUPTED.format(why="server shut down"))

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
            except Exception:
                log.exception("job dispatch failed; retrying")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), timeout=self.poll_interval_s)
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
        while True:
            with self._lock:
                if len(self._inflight) >= self.executor.capacity:
                    return
            claimed = fit_store.claim_next(self.factory)
            if claimed is None:
                return
            try:
                fut = self.executor.submit(WorkUnit(claimed.id))
            except ExecutorUnavailable as exc:
                self._submit_failed(claimed.id, exc)
                return
            self._failures = 0
            with self._lock:
                self._inflight[claimed.id] = fut
            fut.add_done_callback(lambda f, jid=claimed.id: self._done(jid, f))

    def _submit_failed(self, job_id: str, exc: BaseException) -> None:
        """The executor cannot take work: retry later with a growing pause, give up after a
        few."""
        self._state = "broken"
        self._failures += 1
        self._retry_at = time.monotonic() + min(30.0, 2.0 ** self._failures)
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if self._failures >= 3:
            log.error("worker pool cannot start (%s); fit %s failed", first_line, job_id)
            fit_store.finish_failed(self.factory, job_id, f"the fit could not start: the worker "
                                    f"processes cannot be started ({first_line}); see the "
                                    "server log")
            return
        log.warning("could not submit fit %s (%s); it stays queued", job_id, first_line)
        fit_store.unclaim(self.factory, job_id)

    def _done(self, job_id: str, fut: Future) -> None:
        with self._lock:
            self._inflight.pop(job_id, None)
        exc = None if fut.cancelled() else fut.exception()
        if fut.cancelled():
            exc = RuntimeError("the server shut down before the fit started")
        if exc is not None:
            if self.executor.broken(exc) and self._state in ("stopping", "stopped"):
                why = None
            elif self.executor.broken(exc):
                if self._state == "ok":
                    self._state = "broken"
                why = ("its worker process died (out of memory or killed?); try fewer particles "
                       "or runs")
            else:
                why = f"{type(exc).__name__}: {exc}"
            message = (fit_store.INTERRUPTED.format(why="server shut down") if why is None
                       else f"the fit failed: {why}")
            log.error("fit %s did not finish: %s", job_id, message)
            try:
                fit_store.finish_failed(self.factory, job_id, message)
            except Exception:
                log.exception("could not record the failure of fit %s", job_id)
        self.wake()

    # status
    def status(self) -> dict[str, Any]:
        with self._lock:
            running = len(self._inflight)
        queued = fit_store.count_queued(self.factory)
        pool = self._state if self._state in ("ok", "broken") else "stopped"
        return {"ok": pool == "ok", "configured": self.executor.capacity, "running": running,
                "queued": queued, "pool": pool}
