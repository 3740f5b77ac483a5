"""Fit jobs: the job table is the truth, worker processes do the work.

:class:`JobRunner` (owned by the app's lifespan) holds a process pool built from a ``forkserver``
(or ``spawn``) context, never ``fork``: the server process has threads and an event loop, which a
forked child must not inherit. A dispatcher task claims ``queued`` rows (an atomic
``UPDATE ... WHERE status = 'queued'``) while a worker is free and submits only the job id: the
worker process reads the request and the runs' bytes from the database and blob store itself, so
nothing of the user's is pickled.

In the worker, :func:`execute_fit` runs the fitting engine with a progress callback that writes
progress to the row (throttled to ``progress_interval_s``) and reads the cancel flag back; when the
flag is set the callback returns ``True`` and the engine raises ``FitCancelled`` within one PSO
iteration. The worker writes the terminal state itself.

Crash recovery (choice: **fail, do not re-queue**): at start-up every row left ``running`` is
marked ``failed`` with an error saying the server stopped while it ran and that the same request can
be sent again. Re-queuing would be friendlier for a plain restart, but a fit that brought the server
down (memory, a native crash) would bring it down again on every start. ``queued`` rows never
started and simply run. On a graceful shutdown running fits are cancelled with reason
``shutdown`` and end ``failed`` with the same "interrupted" message.

A worker whose server died (SIGKILL) notices on its next progress call (the server's process is
gone, or its row is no longer ``running``), records the fit as interrupted and exits with the
pool's other processes.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import math
import multiprocessing
import os
import shutil
import signal
import threading
import time
import traceback
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.blobs import BlobStore
from app.db import make_engine, make_sessionmaker
from app.tables import FitRow, RunRow, utcnow

__all__ = [
    "INTERRUPTED",
    "JobRunner",
    "WorkerConfig",
    "execute_fit",
    "fit_option_defaults",
    "fit_options_from_request",
    "recover_interrupted_jobs",
]

log = logging.getLogger("hitchfit.jobs")

INTERRUPTED = ("interrupted: the server stopped while this fit was running ({why}); nothing of "
               "it was kept. Submit it again (POST /fits with the same body).")


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker process needs (plain values: it crosses a process boundary)."""

    database_url: str
    data_dir: str
    progress_interval_s: float = 0.25
    fit_time_budget_s: float | None = None


# -- request -> FitOptions -------------------------------------------------------------------

def fit_option_defaults() -> dict[str, Any]:
    """The fitting engine's defaults (``FitOptions`` fields)."""
    from optim.fit import FitOptions

    defaults = FitOptions()
    return {f.name: getattr(defaults, f.name) for f in fields(FitOptions)}


def fit_options_from_request(request: dict[str, Any], run_names: dict[str, str],
                             *, time_budget_s: float | None = None):
    """``optim.fit.FitOptions`` for a stored fit request.

    Parameters
    ----------
    request
        The accepted request body (``FitRequest`` as a dict).
    run_names
        Run id -> run name (weights are given by id over HTTP, by name to the engine).
    time_budget_s
        The server's wall-time budget of the whole job, if any.
    """
    from optim.fit import FitOptions

    kw: dict[str, Any] = {"model": request.get("model") or "velocity",
                          "model_options": dict(request.get("model_options") or {})}
    if request.get("compare") is not None:
        kw["compare"] = tuple(request["compare"])
    for key, value in (request.get("pso") or {}).items():
        if value is not None:
            kw[key] = float(value) if key == "ftol" else int(value)
    window = request.get("window")
    if window:
        kw["window_s"] = (window.get("start_s"), window.get("stop_s"))
    if request.get("bounds"):
        kw["bounds"] = {k: (float(v[0]), float(v[1])) for k, v in request["bounds"].items()}
    if request.get("fixed"):
        kw["fixed"] = {k: float(v) for k, v in request["fixed"].items()}
    if request.get("weights"):
        kw["weights"] = {run_names[k]: float(v) for k, v in request["weights"].items()}
    kw["single_group"] = bool(request.get("single_group", False))
    kw["cross_validate"] = bool(request.get("cross_validate", True))
    if time_budget_s is not None:
        kw["time_budget_s"] = float(time_budget_s)
    return FitOptions(**kw)


def pooled_cost_rms_N(report_dict: dict[str, Any]) -> float | None:
    """RMS residual over all samples of all load cases, from the per-load-case costs."""
    total = weight = 0.0
    for lc in report_dict.get("load_cases", []):
        cost, n = lc.get("cost_rms_N"), lc.get("n_samples") or 1
        if cost is None:
            continue
        total += n * cost * cost
        weight += n
    return math.sqrt(total / weight) if weight else None


# -- the worker process ----------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _init_worker(env: dict[str, str], server_pid: int) -> None:
    """Worker process start: environment, signals, and which server we work for."""
    for key, value in env.items():
        os.environ.setdefault(key, value)
    # Ctrl-C on the server is the server's business; the worker stops through the cancel flag.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # Not our parent: with forkserver that is the fork server, which lives as long as we do.
    _WORKER["server_pid"] = server_pid
    threading.Thread(target=_watch_server, name="hitchfit-server-watch", daemon=True).start()


def _watch_server(poll_s: float = 1.0, grace_s: float = 10.0) -> None:
    """Exit this worker once its server is gone (SIGKILL leaves the pool's pipes open, so an
    idle worker would otherwise wait for work forever). A fit in progress first gets
    ``grace_s`` to notice on its own and record itself as interrupted."""
    while not _server_gone():
        time.sleep(poll_s)
    deadline = time.monotonic() + grace_s
    while _WORKER.get("busy") and time.monotonic() < deadline:
        time.sleep(0.1)
    os._exit(0)


def _process_alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    except OSError:
        try:  # no /proc: ask the kernel
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True
    return stat.rsplit(")", 1)[-1].split()[0] not in ("Z", "X")


def _warm_worker() -> int:
    """Import what a fit needs, so the first fit does not pay for it."""
    import optim.fit  # noqa: F401
    import optim.report  # noqa: F401

    return os.getpid()


def _worker_db(config: WorkerConfig) -> tuple[sessionmaker[Session], BlobStore]:
    key = (config.database_url, config.data_dir)
    if _WORKER.get("key") != key:
        if _WORKER.get("engine") is not None:
            _WORKER["engine"].dispose()
        engine = make_engine(config.database_url)
        _WORKER.update(key=key, engine=engine, factory=make_sessionmaker(engine),
                       blobs=BlobStore(Path(config.data_dir) / "blobs"))
    return _WORKER["factory"], _WORKER["blobs"]


def _server_gone() -> bool:
    server = _WORKER.get("server_pid")
    return server is not None and not _process_alive(server)


class _ProgressWriter:
    """The fit's progress callback: throttled writes of progress, reads of the cancel flag."""

    def __init__(self, factory: sessionmaker[Session], job_id: str, interval_s: float):
        self.factory = factory
        self.job_id = job_id
        self.interval_s = interval_s
        self._last = 0.0
        self._stop = False
        self.reason: str | None = None

    def __call__(self, progress) -> bool:
        if self._stop:
            return True
        now = time.monotonic()
        if now - self._last < self.interval_s:
            return False
        self._last = now
        if _server_gone():
            self._stop, self.reason = True, "orphaned"
            return True
        detail = progress.to_dict() if hasattr(progress, "to_dict") else {}
        cost = getattr(progress, "best_cost_rms_N", None)
        cost = float(cost) if cost is not None and math.isfinite(cost) else None
        fraction = min(1.0, max(0.0, float(getattr(progress, "fraction", 0.0) or 0.0)))
        with self.factory() as session:
            result = session.execute(
                update(FitRow)
                .where(FitRow.id == self.job_id, FitRow.status == "running")
                .values(progress=fraction, best_cost_rms_N=cost, progress_detail=detail,
                        updated_at=utcnow())
                .execution_options(synchronize_session=False)
            )
            flag = session.execute(
                select(FitRow.cancel_requested, FitRow.cancel_reason).where(FitRow.id == self.job_id)
            ).first()
            session.commit()
        if result.rowcount == 0:
            # Not ours any more (a restarted server marked it failed): stop quietly.
            self._stop, self.reason = True, "not-running"
        elif flag is not None and flag[0]:
            self._stop, self.reason = True, flag[1] or "user"
        return self._stop


def _finish(factory: sessionmaker[Session], job_id: str, **values: Any) -> bool:
    values.setdefault("finished_at", utcnow())
    values["updated_at"] = utcnow()
    with factory() as session:
        result = session.execute(
            update(FitRow).where(FitRow.id == job_id, FitRow.status == "running").values(**values)
            .execution_options(synchronize_session=False)
        )
        session.commit()
        return result.rowcount == 1


def execute_fit(job_id: str, config: WorkerConfig) -> str:
    """Run fit ``job_id`` in this (worker) process and record its outcome; returns the status."""
    _WORKER["busy"] = True
    try:
        return _execute_fit(job_id, config)
    finally:
        _WORKER["busy"] = False


def _execute_fit(job_id: str, config: WorkerConfig) -> str:
    from app.problems import ProblemError
    from app.run_store import rebuild_run
    from model.errors import RunFormatError
    from optim.fit import FitCancelled, FitInputError, fit_runs

    factory, blobs = _worker_db(config)
    with factory() as session:
        row = session.get(FitRow, job_id)
        if row is None or row.status != "running":
            return row.status if row is not None else "missing"
        request, run_ids = dict(row.request), list(row.run_ids)
        session.execute(update(FitRow).where(FitRow.id == job_id)
                        .values(worker_pid=os.getpid(), updated_at=utcnow())
                        .execution_options(synchronize_session=False))
        session.commit()
        run_rows = {r.id: r for r in session.scalars(select(RunRow).where(RunRow.id.in_(run_ids)))}

    writer = _ProgressWriter(factory, job_id, config.progress_interval_s)
    out_root = Path(config.data_dir) / "fits"
    partial = out_root / f"{job_id}.partial-{os.getpid()}"
    try:
        missing = [i for i in run_ids if i not in run_rows]
        if missing:
            raise FitInputError(f"run(s) {', '.join(missing)} were deleted before the fit started")
        runs = [rebuild_run(run_rows[i], blobs) for i in run_ids]
        options = fit_options_from_request(request, {i: run_rows[i].name for i in run_ids},
                                           time_budget_s=config.fit_time_budget_s)
        report = fit_runs(runs, options, callback=writer)
        report_dict = report.to_dict()
        artifacts = _write_artifacts(report, runs, partial, out_root / job_id)
    except FitCancelled:
        shutil.rmtree(partial, ignore_errors=True)
        if writer.reason in ("shutdown", "orphaned"):
            why = "server shut down" if writer.reason == "shutdown" else "server process died"
            _finish(factory, job_id, status="failed", error=INTERRUPTED.format(why=why))
            return "failed"
        if writer.reason == "not-running":
            return "gone"
        _finish(factory, job_id, status="cancelled", error=None)
        return "cancelled"
    except (FitInputError, RunFormatError, ProblemError) as exc:
        # ProblemError: a run's stored bytes are gone (rebuild_run says which and what to do).
        shutil.rmtree(partial, ignore_errors=True)
        _finish(factory, job_id, status="failed", error=f"the fit could not run: {exc}")
        return "failed"
    except Exception as exc:
        shutil.rmtree(partial, ignore_errors=True)
        log.error("fit %s failed:\n%s", job_id, traceback.format_exc())
        _finish(factory, job_id, status="failed",
                error=f"internal error during the fit ({type(exc).__name__}: {exc}); this is a "
                "bug in hitchfit, please report it with the fit id")
        return "failed"
    ok = _finish(factory, job_id, status="succeeded", progress=1.0, report=report_dict,
                 artifacts=artifacts, best_cost_rms_N=pooled_cost_rms_N(report_dict), error=None)
    if not ok:
        shutil.rmtree(out_root / job_id, ignore_errors=True)
        return "gone"
    return "succeeded"


def _write_artifacts(report, runs, partial: Path, final: Path) -> list[str]:
    """report.json, .md, .html, runs.csv and plots/, written aside and renamed into place."""
    from optim.report import write_report

    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    written = write_report(report, runs, partial, plots=True)
    names = sorted(str(Path(p).resolve().relative_to(partial.resolve())) for p in written.values())
    shutil.rmtree(final, ignore_errors=True)
    os.replace(partial, final)
    return names


# -- start-up recovery -----------------------------------------------------------------------

def recover_interrupted_jobs(factory: sessionmaker[Session], fits_dir: Path) -> dict[str, int]:
    """Mark jobs a previous server left ``running`` as failed; drop half-written report dirs."""
    now = utcnow()
    with factory() as session:
        failed = session.execute(
            update(FitRow).where(FitRow.status == "running")
            .values(status="failed", finished_at=now, updated_at=now,
                    error=INTERRUPTED.format(why="crash or restart"))
            .execution_options(synchronize_session=False)
        ).rowcount
        cancelled = session.execute(
            update(FitRow).where(FitRow.status == "queued", FitRow.cancel_requested.is_(True))
            .values(status="cancelled", finished_at=now, updated_at=now)
            .execution_options(synchronize_session=False)
        ).rowcount
        session.commit()
    if fits_dir.is_dir():
        for d in fits_dir.iterdir():
            if ".partial-" in d.name:
                shutil.rmtree(d, ignore_errors=True)
    return {"failed": failed, "cancelled": cancelled}


# -- the runner in the server process --------------------------------------------------------

# Imported once by the fork server, so each worker forks with numpy, scipy, pyswarms and the
# fitting code already loaded instead of importing them again.
_FORKSERVER_PRELOAD = ["app.jobs", "optim.fit", "optim.report", "model.formats"]


def _mp_context():
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" in methods:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(_FORKSERVER_PRELOAD)
        return ctx
    return multiprocessing.get_context("spawn")


class JobRunner:
    """Claims queued fits and runs them in a process pool; see the module docstring."""

    def __init__(self, factory: sessionmaker[Session], config: WorkerConfig, workers: int,
                 *, warm: bool = True, poll_interval_s: float = 1.0,
                 shutdown_grace_s: float = 10.0):
        self.factory = factory
        self.config = config
        self.workers = workers
        self.poll_interval_s = poll_interval_s
        self.shutdown_grace_s = shutdown_grace_s
        self.warm = warm
        self._pool: ProcessPoolExecutor | None = None
        self._inflight: dict[str, Future] = {}
        self._lock = threading.Lock()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._state = "stopped"
        self._failures = 0
        self._retry_at = 0.0
        self._dispatching = threading.Lock()

    # lifecycle
    def _new_pool(self) -> ProcessPoolExecutor:
        env = {"MPLBACKEND": "Agg"}
        pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=_mp_context(),
                                   initializer=_init_worker, initargs=(env, os.getpid()))
        if self.warm:
            for _ in range(self.workers):
                pool.submit(_warm_worker).add_done_callback(self._warm_done)
        return pool

    def _warm_done(self, fut: Future) -> None:
        if fut.cancelled():
            return
        exc = fut.exception()
        if exc is not None and not isinstance(exc, BrokenProcessPool):
            log.warning("worker warm-up failed: %s", exc)

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._pool = self._new_pool()
        self._state = "ok"
        self._task = asyncio.create_task(self._dispatch_loop(), name="hitchfit-dispatcher")

    async def stop(self) -> None:
        self._state = "stopping"
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await asyncio.to_thread(self._shutdown_pool)
        self._state = "stopped"

    def _shutdown_pool(self) -> None:
        # A dispatch pass may still be running in its thread (cancelling the task does not stop
        # it): let it finish before the pool and the database go away.
        with self._dispatching:
            pass
        with self._lock:
            inflight = dict(self._inflight)
        if inflight:
            with self.factory() as session:
                session.execute(
                    update(FitRow).where(FitRow.id.in_(list(inflight)), FitRow.status == "running")
                    .values(cancel_requested=True, cancel_reason="shutdown")
                    .execution_options(synchronize_session=False))
                session.commit()
            concurrent.futures.wait(list(inflight.values()), timeout=self.shutdown_grace_s)
        pool, self._pool = self._pool, None
        if pool is None:
            return
        if any(not f.done() for f in inflight.values()):
            # Fits that ignored the cancel flag past the grace period: stop their processes
            # (ProcessPoolExecutor has no public way to before Python 3.14).
            for p in list((getattr(pool, "_processes", None) or {}).values()):
                if p.is_alive():
                    p.terminate()
        # Joins the pool's management thread, so every done-callback has run when this returns.
        pool.shutdown(wait=True, cancel_futures=True)
        leftovers = [jid for jid, fut in inflight.items() if not fut.done()]
        if leftovers:
            self._mark_failed(leftovers, INTERRUPTED.format(why="server shut down"))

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
            self._restart_pool()
        with self._lock:
            free = self.workers - len(self._inflight)
        if free <= 0 or self._pool is None:
            return
        with self.factory() as session:
            ids = list(session.scalars(
                select(FitRow.id).where(FitRow.status == "queued",
                                        FitRow.cancel_requested.is_(False))
                .order_by(FitRow.created_at, FitRow.id).limit(free)))
        for job_id in ids:
            if not self._claim(job_id):
                continue
            try:
                fut = self._pool.submit(execute_fit, job_id, self.config)
            except (BrokenProcessPool, RuntimeError, OSError) as exc:
                self._pool_failed(job_id, exc)
                return
            self._failures = 0
            with self._lock:
                self._inflight[job_id] = fut
            fut.add_done_callback(lambda f, jid=job_id: self._done(jid, f))

    def _claim(self, job_id: str) -> bool:
        now = utcnow()
        with self.factory() as session:
            result = session.execute(
                update(FitRow).where(FitRow.id == job_id, FitRow.status == "queued",
                                     FitRow.cancel_requested.is_(False))
                .values(status="running", started_at=now, updated_at=now)
                .execution_options(synchronize_session=False))
            session.commit()
            return result.rowcount == 1

    def _pool_failed(self, job_id: str, exc: BaseException) -> None:
        """The pool cannot take work: retry later with a growing pause, give up after a few."""
        self._state = "broken"
        self._failures += 1
        self._retry_at = time.monotonic() + min(30.0, 2.0 ** self._failures)
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if self._failures >= 3:
            log.error("worker pool cannot start (%s); fit %s failed", first_line, job_id)
            self._mark_failed([job_id], f"the fit could not start: the worker processes cannot "
                              f"be started ({first_line}); see the server log")
            return
        log.warning("could not submit fit %s (%s); it stays queued", job_id, first_line)
        self._unclaim(job_id)

    def _unclaim(self, job_id: str) -> None:
        with self.factory() as session:
            session.execute(update(FitRow).where(FitRow.id == job_id, FitRow.status == "running")
                            .values(status="queued", started_at=None)
                            .execution_options(synchronize_session=False))
            session.commit()

    def _done(self, job_id: str, fut: Future) -> None:
        with self._lock:
            self._inflight.pop(job_id, None)
        exc = None if fut.cancelled() else fut.exception()
        if fut.cancelled():
            exc = RuntimeError("the server shut down before the fit started")
        if exc is not None:
            if isinstance(exc, BrokenProcessPool) and self._state in ("stopping", "stopped"):
                why = None
            elif isinstance(exc, BrokenProcessPool):
                if self._state == "ok":
                    self._state = "broken"
                why = ("its worker process died (out of memory or killed?); try fewer particles "
                       "or runs")
            else:
                why = f"{type(exc).__name__}: {exc}"
            message = (INTERRUPTED.format(why="server shut down") if why is None
                       else f"the fit failed: {why}")
            log.error("fit %s did not finish: %s", job_id, message)
            try:
                self._mark_failed([job_id], message)
            except Exception:
                log.exception("could not record the failure of fit %s", job_id)
        self.wake()

    def _mark_failed(self, job_ids: list[str], error: str) -> None:
        now = utcnow()
        with self.factory() as session:
            session.execute(
                update(FitRow).where(FitRow.id.in_(job_ids), FitRow.status == "running")
                .values(status="failed", error=error, finished_at=now, updated_at=now)
                .execution_options(synchronize_session=False))
            session.commit()

    def _restart_pool(self) -> None:
        log.warning("worker pool broken; starting a new one")
        old, self._pool = self._pool, None
        if old is not None:
            old.shutdown(wait=False, cancel_futures=True)
        self._pool = self._new_pool()
        self._state = "ok"

    # status
    def status(self) -> dict[str, Any]:
        with self._lock:
            running = len(self._inflight)
        with self.factory() as session:
            queued = session.scalar(select(func.count()).select_from(FitRow)
                                    .where(FitRow.status == "queued")) or 0
        pool = self._state if self._state in ("ok", "broken") else "stopped"
        return {"ok": pool == "ok", "configured": self.workers, "running": running,
                "queued": int(queued), "pool": pool}
