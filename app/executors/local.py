"""The local executor: a process pool on this machine.

The pool is built from a ``forkserver`` (or ``spawn``) context, never ``fork``: the server
process has threads and an event loop, which a forked child must not inherit. Units are whole
fits (:func:`app.worker.execute_fit`); only the fit id and a :class:`app.worker.WorkerConfig`
cross the process boundary.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

from app.executors import ExecutorUnavailable, WorkUnit
from app.worker import WorkerConfig, execute_fit, init_worker, warm_worker

__all__ = ["LocalExecutor"]

log = logging.getLogger("hitchfit.jobs")

# Imported once by the fork server, so each worker forks with numpy, scipy, pyswarms and the
# fitting code already loaded instead of importing them again.
_FORKSERVER_PRELOAD = ["app.worker", "optim.fit", "optim.report", "model.formats"]


def _mp_context():
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" in methods:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(_FORKSERVER_PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")


class LocalExecutor:
    """``capacity`` worker processes on this machine (see the module docstring)."""

    def __init__(self, config: WorkerConfig, capacity: int, *, warm: bool = True):
        self.config = config
        self.capacity = capacity
        self.warm = warm
        self._pool: ProcessPoolExecutor | None = None

    def _new_pool(self) -> ProcessPoolExecutor:
        env = {"MPLBACKEND": "Agg"}
        # The store's credentials as the server has them now: the fork server, and so every
        # worker it forks, may have been started before they were set.
        env.update({k: v for k, v in os.environ.items() if k.startswith("AWS_")})
        pool = ProcessPoolExecutor(max_workers=self.capacity, mp_context=_mp_context(),
                                   initializer=init_worker, initargs=(env, os.getpid()))
        if self.warm:
            for _ in range(self.capacity):
                pool.submit(warm_worker).add_done_callback(self._warm_done)
        return pool

    @staticmethod
    def _warm_done(fut: Future) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is not None and not isinstance(exc, BrokenProcessPool):
            log.warning("worker warm-up failed: %s", exc)

    def start(self) -> None:
        self._pool = self._new_pool()

    def submit(self, unit: WorkUnit) -> Future[str]:
        if self._pool is None:
            raise ExecutorUnavailable("the worker pool is not running")
        if unit.load_case is not None:
            raise ValueError("the local executor runs whole fits")
        try:
            return self._pool.submit(execute_fit, unit.fit_id, unit.attempt, self.config)
        except (BrokenProcessPool, RuntimeError, OSError) as exc:
            raise ExecutorUnavailable(str(exc).strip() or type(exc).__name__) from exc

    def broken(self, exc: BaseException) -> bool:
        return isinstance(exc, BrokenProcessPool)

    def restart(self) -> None:
        old, self._pool = self._pool, None
        if old is not None:
            old.shutdown(wait=False, cancel_futures=True)
        self._pool = self._new_pool()

    def shutdown(self, *, terminate: bool) -> None:
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if terminate:
            # ProcessPoolExecutor has no public way to stop running work before Python 3.14.
            for p in list((getattr(pool, "_processes", None) or {}).values()):
                if p.is_alive():
                    p.terminate()
        # Joins the pool's management thread, so every done-callback has run when this returns.
        pool.shutdown(wait=True, cancel_futures=True)

    def where(self) -> str:
        return f"local process pool ({self.capacity} worker(s))"
