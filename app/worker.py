"""What runs in a worker process: read a claimed fit and its runs' bytes, fit, write the report.

An executor (:mod:`app.executors`) hands the worker only a fit id and a :class:`WorkerConfig`:
the worker reads the stored options and the runs' bytes from the database and blob store itself,
so nothing of the user's is pickled. It runs the fitting engine with a progress callback that
writes progress to the row (throttled to ``progress_interval_s``) and reads the cancel flag back;
when the flag is set the callback returns ``True`` and the engine raises ``FitCancelled`` within
one PSO iteration. The worker writes the terminal state itself, through :mod:`app.fit_store`,
every write fenced by the claim's attempt: a write of an execution whose claim was taken over
changes nothing and tells the worker to stop.

A worker whose server died (SIGKILL) notices on its next progress call and stops without writing
anything: the fit's lease, no longer renewed, expires and a reaper puts the fit back in the
queue (:func:`app.fit_store.reap`). Its pool's processes then exit. On a graceful shutdown the
fit goes back to the queue at once (:func:`app.fit_store.release`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import shutil
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app import fit_store, scratch
from app.blobs import BlobStore
from app.db import make_engine, make_sessionmaker
from app.errors import RunBytesLost
from app.storage import NO_SPACE_ERRNOS, storage_full
from model.jsonsafe import json_safe

__all__ = ["WorkerConfig", "execute_fit", "init_worker", "pooled_cost_rms_N", "warm_worker"]

log = logging.getLogger("hitchfit.jobs")


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker process needs (plain values: it crosses a process boundary)."""

    database_url: str
    data_dir: str
    progress_interval_s: float = 0.25
    fit_time_budget_s: float | None = None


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


# -- the process ------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def init_worker(env: dict[str, str], server_pid: int) -> None:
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


def warm_worker() -> int:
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


# -- one fit ----------------------------------------------------------------------------------

class _ProgressWriter:
    """The fit's progress callback: throttled writes of progress, reads of the cancel flag."""

    def __init__(self, factory: sessionmaker[Session], job_id: str, attempt: int,
                 interval_s: float):
        self.factory = factory
        self.job_id = job_id
        self.attempt = attempt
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
        state = fit_store.record_progress(
            self.factory, self.job_id, self.attempt,
            fraction=min(1.0, max(0.0, float(getattr(progress, "fraction", 0.0) or 0.0))),
            best_cost_rms_N=json_safe(getattr(progress, "best_cost_rms_N", None)),
            detail=progress.to_dict() if hasattr(progress, "to_dict") else {})
        if not state.running:
            # Not this execution's any more (reaped and claimed again): stop quietly.
            self._stop, self.reason = True, "not-running"
        elif state.cancel_requested:
            self._stop, self.reason = True, state.cancel_reason or "user"
        return self._stop


def _options(job: fit_store.FitJob, runs, time_budget_s: float | None):
    from app.fit_request import fit_options_from_request
    from optim.options import FitOptions

    if job.options is not None:
        options = FitOptions.from_dict(job.options)
    else:  # queued before the options were stored
        options = fit_options_from_request(job.request,
                                           {i: r.name for i, r in zip(job.run_ids, runs,
                                                                      strict=True)})
    return dataclasses.replace(options, time_budget_s=time_budget_s)


def execute_fit(job_id: str, attempt: int, config: WorkerConfig) -> str:
    """Run claim ``attempt`` of fit ``job_id`` in this (worker) process and record its outcome.

    Returns
    -------
    str
        The status written (``succeeded``, ``failed``, ``cancelled``, ``queued`` when given
        back on shutdown), ``stale`` when the claim was not (or no longer) this execution's,
        ``abandoned`` when the server died (nothing written), ``missing`` for no such fit.
    """
    _WORKER["busy"] = True
    try:
        return _execute_fit(job_id, attempt, config)
    finally:
        _WORKER["busy"] = False


def _execute_fit(job_id: str, attempt: int, config: WorkerConfig) -> str:
    from app.run_store import rebuild_run
    from model.errors import RunFormatError
    from optim.fit import FitCancelled, FitInputError, fit_runs
    from optim.options import RunMeta, check

    factory, blobs = _worker_db(config)
    job = fit_store.start(factory, job_id, attempt, worker_pid=os.getpid())
    if job is None:
        return "missing"
    if job.status != "running":
        return "stale" if job.status in ("running", "stale") else job.status

    claim = fit_store.ClaimedFit(job_id, attempt)
    writer = _ProgressWriter(factory, job_id, attempt, config.progress_interval_s)
    out_root = Path(config.data_dir) / "fits"
    partial = out_root / f"{job_id}.partial-{scratch.tag()}"
    try:
        missing = [i for i in job.run_ids if i not in job.runs]
        if missing:
            raise FitInputError(f"run(s) {', '.join(missing)} were deleted before the fit started")
        t_read = time.perf_counter()
        runs = [rebuild_run(job.runs[i], blobs) for i in job.run_ids]
        read_s = time.perf_counter() - t_read
        options = _options(job, runs, config.fit_time_budget_s)
        check(options, [RunMeta.of_run(r, source=i) for r, i in zip(runs, job.run_ids,
                                                                     strict=True)])
        report = fit_runs(runs, options, callback=writer)
        report.set_timing("reading", read_s)
        artifacts = _write_artifacts(report, runs, partial)
        # The row stores the document report.json holds, so GET /fits/{id} and the report file
        # never differ (the file adds the load-transfer analysis of the runs to the engine's report).
        report_dict = json.loads((partial / "report.json").read_text(encoding="utf-8"))
    except FitCancelled:
        shutil.rmtree(partial, ignore_errors=True)
        if writer.reason == "shutdown":
            fit_store.release(factory, job_id, attempt)
            return "queued"
        if writer.reason == "orphaned":
            return "abandoned"
        if writer.reason == "not-running":
            return "stale"
        return "cancelled" if fit_store.finish_cancelled(factory, job_id, attempt) else "stale"
    except (FitInputError, RunFormatError, RunBytesLost) as exc:
        # RunBytesLost: a run's stored bytes are gone (its message says which and what to do).
        shutil.rmtree(partial, ignore_errors=True)
        return _failed(factory, claim, f"the fit could not run: {exc}")
    except OSError as exc:
        shutil.rmtree(partial, ignore_errors=True)
        if exc.errno not in NO_SPACE_ERRNOS:
            log.error("fit %s failed:\n%s", job_id, traceback.format_exc())
            return _failed(factory, claim, f"internal error during the fit ({type(exc).__name__}: "
                           f"{exc}); this is a bug in hitchfit, please report it with the fit id")
        # A full or read-only disk is the storage's condition, not a bug: say where and what to do.
        return _failed(factory, claim, storage_full(
            exc, out_root, "the fit's report", outcome="the fit's result was not kept",
            retry="start the fit again").message)
    except Exception as exc:
        shutil.rmtree(partial, ignore_errors=True)
        log.error("fit %s failed:\n%s", job_id, traceback.format_exc())
        return _failed(factory, claim,
                       f"internal error during the fit ({type(exc).__name__}: {exc}); this is a "
                       "bug in hitchfit, please report it with the fit id")

    def publish() -> None:
        final = out_root / job_id
        shutil.rmtree(final, ignore_errors=True)
        os.replace(partial, final)

    try:
        ok = fit_store.finish_succeeded(factory, job_id, attempt, report=report_dict,
                                        artifacts=artifacts,
                                        best_cost_rms_N=pooled_cost_rms_N(report_dict),
                                        publish=publish)
    finally:
        shutil.rmtree(partial, ignore_errors=True)  # still there unless published
    return "succeeded" if ok else "stale"


def _failed(factory: sessionmaker[Session], claim: fit_store.ClaimedFit, error: str) -> str:
    return "failed" if fit_store.finish_failed(factory, claim, error) else "stale"


def _write_artifacts(report, runs, partial: Path) -> list[str]:
    """report.json, .md, .html, runs.csv and plot-data.npz, written aside in ``partial`` (renamed
    into place only under the claim, by ``finish_succeeded``'s ``publish``).

    No plot is drawn here: drawing took most of a fit job's time, and a report is read long
    before, if ever, all its plots are looked at. The artifacts list every plot as
    ``plots/<name>.png`` and ``.svg`` all the same: each is drawn from plot-data.npz when it is
    first asked for (:mod:`app.plot_cache`), and the reports link them.
    """
    from optim.plots import PLOT_DATA_FILE, PLOT_FORMATS, read_plot_names
    from optim.report import write_report

    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    written = write_report(report, runs, partial, plots=False, plot_data=True)
    files = [str(Path(p).resolve().relative_to(partial.resolve())) for p in written.values()]
    names = read_plot_names(partial / PLOT_DATA_FILE)
    return sorted(files + [f"plots/{name}.{fmt}" for name in names for fmt in PLOT_FORMATS])
