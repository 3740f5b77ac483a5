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

from app import fit_store
from app.blobs import BlobStore
from app.db import make_engine, make_sessionmaker
from app.errors import RunBytesLost
from app.fit_files import FitFiles, digests
from app.storage import NO_SPACE_ERRNOS, storage_full
from app.tables import utcnow
from model.jsonsafe import json_safe

__all__ = ["WorkerConfig", "budget_shares", "execute_fit", "execute_unit", "fit_one_unit",
           "init_worker", "plan_units", "pooled_cost_rms_N", "unit_document", "unit_result",
           "warm_worker"]

log = logging.getLogger("hitchfit.jobs")


@dataclass(frozen=True)
class WorkerConfig:
    """What a worker process needs (plain values: it crosses a process boundary)."""

    database_url: str
    data_dir: str
    progress_interval_s: float = 0.25
    fit_time_budget_s: float | None = None
    lease_s: float = 30.0
    """The fit's lease a unit on a cluster renews with its progress (the server's lease)."""
    store_url: str | None = None
    """The store of the runs' bytes and the fits' files (:mod:`app.store`); default
    ``data_dir``. Workers open it themselves: its credentials are their environment's."""
    store_endpoint_url: str | None = None

    def open_store(self):
        """The :class:`app.store.Store` this configuration names."""
        from app.store import open_store

        return open_store(self.store_url or self.data_dir, endpoint_url=self.store_endpoint_url)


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
    """Import what a fit needs, and load the closed loop's compiled kernel, so the first fit
    does not pay for it."""
    import optim.fit  # noqa: F401
    import optim.report  # noqa: F401
    from model.closed_loop import load_kernel

    load_kernel()

    return os.getpid()


def _worker_db(config: WorkerConfig) -> tuple[sessionmaker[Session], BlobStore]:
    key = (config.database_url, config.data_dir, config.store_url, config.store_endpoint_url)
    if _WORKER.get("key") != key:
        if _WORKER.get("engine") is not None:
            _WORKER["engine"].dispose()
        engine = make_engine(config.database_url)
        store = config.open_store()
        _WORKER.update(key=key, engine=engine, factory=make_sessionmaker(engine),
                       blobs=BlobStore(store.child("blobs")), files=FitFiles(store))
    return _WORKER["factory"], _WORKER["blobs"]


def _fit_files(config: WorkerConfig) -> FitFiles:
    _worker_db(config)
    return _WORKER["files"]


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
        state = self._record(
            fraction=min(1.0, max(0.0, float(getattr(progress, "fraction", 0.0) or 0.0))),
            best_cost_rms_N=json_safe(getattr(progress, "best_cost_rms_N", None)),
            detail=progress.to_dict() if hasattr(progress, "to_dict") else {})
        if not state.running:
            # Not this execution's any more (reaped and claimed again): stop quietly.
            self._stop, self.reason = True, "not-running"
        elif state.cancel_requested:
            self._stop, self.reason = True, state.cancel_reason or "user"
        return self._stop

    def _record(self, **progress: Any) -> fit_store.Progress:
        return fit_store.record_progress(self.factory, self.job_id, self.attempt, **progress)


class _UnitProgressWriter(_ProgressWriter):
    """The progress callback of one unit of a fit on a cluster (its own attempt fences it)."""

    def __init__(self, factory: sessionmaker[Session], job_id: str, attempt: int, unit: int,
                 token: int, config: WorkerConfig, *, n_units: int = 1):
        super().__init__(factory, job_id, attempt, config.progress_interval_s)
        self.unit, self.token, self.lease_s, self.n_units = unit, token, config.lease_s, n_units

    def _record(self, **progress: Any) -> fit_store.Progress:
        # The engine fitted this load case alone: say which of the fit's it is.
        progress["detail"] = {**progress.get("detail", {}), "load_case": self.unit,
                              "n_load_cases": self.n_units}
        return fit_store.record_unit_progress(self.factory, self.job_id, self.attempt, self.unit,
                                              self.token, lease_s=self.lease_s, **progress)


class _UnitHeartbeat:
    """Renews a running unit's fit lease every third of the lease, in a thread, for as long as
    the unit runs: on a cluster no server may be left to renew it. A renewal that finds the
    claim gone stops the unit at its next progress call."""

    def __init__(self, writer: _UnitProgressWriter):
        self.writer = writer
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="hitchfit-unit-lease",
                                        daemon=True)

    def __enter__(self) -> _UnitHeartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join(timeout=10)

    def _run(self) -> None:
        w = self.writer
        while not self._done.wait(max(0.1, w.lease_s / 3)):
            try:
                held = fit_store.renew_unit(w.factory, w.job_id, w.attempt, w.unit, w.token,
                                            lease_s=w.lease_s)
            except Exception as exc:  # the database is away: the progress writes will say so
                log.warning("fit %s unit %d: could not renew the lease: %s", w.job_id, w.unit, exc)
                continue
            if not held:
                w._stop, w.reason = True, "not-running"
                return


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


def _inputs(job: fit_store.FitJob, blobs: BlobStore, time_budget_s: float | None):
    """The fit's runs, read again from their bytes (each checked against its sha256), and its
    options, checked against them."""
    from app.run_store import rebuild_run
    from optim.fit import FitInputError
    from optim.options import RunMeta, check

    missing = [i for i in job.run_ids if i not in job.runs]
    if missing:
        raise FitInputError(f"run(s) {', '.join(missing)} were deleted before the fit started")
    runs = [rebuild_run(job.runs[i], blobs) for i in job.run_ids]
    options = _options(job, runs, time_budget_s)
    check(options, [RunMeta.of_run(r, source=i) for r, i in zip(runs, job.run_ids, strict=True)])
    return runs, options


def _unit_inputs(job: fit_store.FitJob, blobs: BlobStore, time_budget_s: float | None,
                 run_ids: list[str] | None):
    """The runs of one load case (``run_ids``) and the fit's options for them (weights of
    other runs dropped: they are the other units'); every run for a unit without its list."""
    from app.run_store import rebuild_run
    from optim.fit import FitInputError
    from optim.options import FitOptions, RunMeta, check

    if run_ids is None or job.options is None:
        return _inputs(job, blobs, time_budget_s)
    missing = [i for i in run_ids if i not in job.runs]
    if missing:
        raise FitInputError(f"run(s) {', '.join(missing)} were deleted before the fit started")
    runs = [rebuild_run(job.runs[i], blobs) for i in run_ids]
    names = {r.name for r in runs}
    options = FitOptions.from_dict(job.options)
    options = dataclasses.replace(options, time_budget_s=time_budget_s, weights={
        k: v for k, v in options.weights.items() if k in names})
    if len(run_ids) < len(job.run_ids):
        # One load case's runs: its unit fits that load case alone (the model across payloads,
        # if the fit has one, is the unit that reads every run).
        options = dataclasses.replace(options, payload_model="per-load-case")
    check(options, [RunMeta.of_run(r, source=i) for r, i in zip(runs, run_ids, strict=True)])
    return runs, options


def fit_one_unit(runs, options, unit: int, callback, worker: str):
    """Fit load case ``unit`` of a fit from ``runs``: that load case's runs alone (a worker
    reads no others) or every run of the fit. The engine's own :func:`optim.fit.fit_unit`, so
    the result is the one a local fit computes for that load case.

    Returns
    -------
    tuple
        The :class:`optim.fit.UnitResult` (its ``index`` the fit's load case, its load case's
        ``executor`` the Dask ``worker``) and the time budget's warning, if any.
    """
    from optim.fit import fit_unit, plan_fit

    plan = plan_fit(runs, options)
    index = 0 if plan.n_units == 1 else unit
    t0 = time.perf_counter()
    progress = plan.job(callback, t0, units=[index])
    result = fit_unit(plan, index, progress)
    result.index = unit
    (result.fit or result.across.fit).executor = {"backend": "dask", "worker": worker}
    return result, progress.budget_warning(time.perf_counter() - t0)


def _execute_fit(job_id: str, attempt: int, config: WorkerConfig) -> str:
    from optim.fit import fit_runs

    factory, blobs = _worker_db(config)
    job = fit_store.start(factory, job_id, attempt, worker_pid=os.getpid())
    if job is None:
        return "missing"
    if job.status != "running":
        return "stale" if job.status in ("running", "stale") else job.status

    claim = fit_store.ClaimedFit(job_id, attempt)
    writer = _ProgressWriter(factory, job_id, attempt, config.progress_interval_s)
    files = _fit_files(config)
    out_root = files.scratch_root(job_id)
    partial: Path | None = None
    try:
        t_read = time.perf_counter()
        runs, options = _inputs(job, blobs, config.fit_time_budget_s)
        read_s = time.perf_counter() - t_read
        report = fit_runs(runs, options, callback=writer)
        report.set_timing("reading", read_s)
        where = {"backend": "local", "worker": str(os.getpid())}
        for lc in report.load_cases + ([report.across_payload.fit] if report.across_payload
                                       else []):
            lc.executor = dict(where)
        partial = files.partial(job_id)  # a full disk here is the fit's outcome too
        artifacts, report_dict = _written(report, runs, partial)
    except Exception as exc:
        return _ended_by(exc, factory, claim, writer.reason, partial, out_root)
    return _publish(factory, files, job_id, attempt, partial, report_dict, artifacts)


def _written(report, runs, partial: Path) -> tuple[list[str], dict[str, Any]]:
    artifacts = _write_artifacts(report, runs, partial)
    # The row stores the document report.json holds, so GET /fits/{id} and the report file
    # never differ (the file adds the load-transfer analysis of the runs to the engine's report).
    return artifacts, json.loads((partial / "report.json").read_text(encoding="utf-8"))


def _stopped(factory: sessionmaker[Session], job_id: str, attempt: int,
             reason: str | None) -> str:
    """Record (or not) a fit stopped by its progress callback, by why it was asked to stop."""
    if reason == "shutdown":
        fit_store.release(factory, job_id, attempt)
        return "queued"
    if reason == "orphaned":
        return "abandoned"
    if reason == "not-running":
        return "stale"
    return "cancelled" if fit_store.finish_cancelled(factory, job_id, attempt) else "stale"


def _ended_by(exc: Exception, factory: sessionmaker[Session], claim: fit_store.ClaimedFit,
              reason: str | None, partial: Path | None, out_root: Path | str) -> str:
    """Record what an execution that raised ``exc`` ends its fit as (its files written aside
    removed), and return that: stopped by its progress callback (``reason``), refused input,
    a disk that took no more, or a bug."""
    from model.errors import RunFormatError
    from optim.fit import FitCancelled, FitInputError

    if partial is not None:
        shutil.rmtree(partial, ignore_errors=True)
    if isinstance(exc, FitCancelled):
        return _stopped(factory, claim.id, claim.attempt, reason)
    if isinstance(exc, FitInputError | RunFormatError | RunBytesLost):
        # RunBytesLost: a run's stored bytes are gone (its message says which and what to do).
        return _failed(factory, claim, f"the fit could not run: {exc}")
    if isinstance(exc, OSError) and exc.errno in NO_SPACE_ERRNOS:
        # A full or read-only disk is the storage's condition, not a bug: say where and what to do.
        return _failed(factory, claim, storage_full(
            exc, out_root, "the fit's report", outcome="the fit's result was not kept",
            retry="start the fit again").message)
    return _internal_error(factory, claim, exc)


def _internal_error(factory: sessionmaker[Session], claim: fit_store.ClaimedFit,
                    exc: BaseException) -> str:
    log.error("fit %s failed:\n%s", claim.id, traceback.format_exc())
    return _failed(factory, claim,
                   f"internal error during the fit ({type(exc).__name__}: {exc}); this is a "
                   "bug in hitchfit, please report it with the fit id")


def _publish(factory: sessionmaker[Session], files: FitFiles, job_id: str, attempt: int,
             partial: Path, report_dict: dict[str, Any], artifacts: list[str]) -> str:
    """Record the fit succeeded and put its files in the store (with their sha256), under the
    claim."""
    try:
        ok = fit_store.finish_succeeded(factory, job_id, attempt, report=report_dict,
                                        artifacts=artifacts,
                                        best_cost_rms_N=pooled_cost_rms_N(report_dict),
                                        publish=lambda: files.publish(job_id, partial),
                                        files=digests(partial))
    finally:
        shutil.rmtree(partial, ignore_errors=True)  # still there unless published
    return "succeeded" if ok else "stale"


# -- one load case on a cluster --------------------------------------------------------------

def plan_units(job_id: str, attempt: int, config: WorkerConfig, *,
               parallel: int) -> list[int] | str:
    """Split claim ``attempt`` of a fit into units, one per load case (run by the server that
    claimed it, before it sends the units to a cluster).

    The fit's time budget is shared out over the units as they are written: unit ``i`` of
    budget weight ``w_i`` (:meth:`optim.fit.FitPlan.unit_work`) gets
    ``min(B, B * w_i * k / sum(w))``, ``k`` the units that can run at once (``parallel``, at
    most the number of units), so that ``k`` workers busy with them end near the budget.

    Returns
    -------
    list of int or str
        The units to run (those an earlier claim finished are kept:
        :func:`app.fit_store.plan_units`); else the fit's status as recorded here (``failed``:
        its runs or options were refused, as a worker would refuse them) or ``stale`` /
        ``missing``.
    """
    from model.errors import RunFormatError
    from optim.fit import FitInputError, plan_fit

    factory, blobs = _worker_db(config)
    job = fit_store.start(factory, job_id, attempt, worker_pid=None)
    if job is None:
        return "missing"
    if job.status != "running":
        return "stale" if job.status in ("running", "stale") else job.status
    claim = fit_store.ClaimedFit(job_id, attempt)
    try:
        runs, options = _inputs(job, blobs, config.fit_time_budget_s)
        plan = plan_fit(runs, options)
    except (FitInputError, RunFormatError, RunBytesLost) as exc:
        return _failed(factory, claim, f"the fit could not run: {exc}")
    except Exception as exc:
        return _internal_error(factory, claim, exc)
    shares = budget_shares(plan, options.time_budget_s, parallel)
    ids = {id(r): i for r, i in zip(runs, job.run_ids, strict=True)}
    units = [(float(plan.unit_work(i)[0]), shares[i], [ids[id(r)] for r in plan.unit_runs(i)])
             for i in range(plan.n_units)]
    todo = fit_store.plan_units(factory, job_id, attempt, units)
    return "stale" if todo is None else todo


def budget_shares(plan, budget_s: float | None, parallel: int) -> list[float | None]:
    """Each unit's share of a whole fit's time budget when ``parallel`` units run at once
    (see :func:`plan_units`); ``None`` each without a budget."""
    work = [plan.unit_work(i)[1] for i in range(plan.n_units)]
    if budget_s is None:
        return [None] * len(work)
    k = max(1, min(parallel, plan.n_units))
    total = sum(work) or 1.0
    return [min(budget_s, budget_s * w * k / total) for w in work]


def cluster_worker() -> str:
    """This Dask worker's address (outside a Dask worker: this process's id)."""
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return str(os.getpid())


def unit_document(result, note: str | None) -> dict[str, Any]:
    """A unit's result as plain JSON (the report's own encodings): what a unit row stores and
    a batch fit's unit returns."""
    return {"index": result.index,
            "fit": None if result.fit is None else result.fit.to_dict(),
            "comparison": None if result.comparison is None else result.comparison.to_dict(),
            "across": None if result.across is None else result.across.to_dict(),
            "held_out": {name: [[label, json_safe(rmse)] for label, rmse in folds]
                         for name, folds in result.held_out.items()},
            "note": note}


def unit_result(doc: dict[str, Any]):
    """The :class:`optim.fit.UnitResult` of :func:`unit_document`'s output."""
    from optim.fit import UnitResult
    from optim.result import AcrossPayloadFit, LoadCaseFit, ModelComparison

    return UnitResult(
        index=int(doc["index"]),
        fit=None if doc.get("fit") is None else LoadCaseFit.from_dict(doc["fit"]),
        comparison=(None if doc.get("comparison") is None
                    else ModelComparison.from_dict(doc["comparison"])),
        held_out={name: [(str(label), math.nan if rmse is None else float(rmse))
                         for label, rmse in folds] for name, folds in doc["held_out"].items()},
        across=None if doc.get("across") is None else AcrossPayloadFit.from_dict(doc["across"]))


def execute_unit(job_id: str, attempt: int, unit: int, config: WorkerConfig) -> str:
    """Run load case ``unit`` of claim ``attempt`` of a fit on this (cluster) worker, store its
    result, and, when it is the last one stored, assemble the report and record the fit.

    Returns
    -------
    str
        ``unit-done`` (stored; others still running), or the fit's status as this execution
        wrote it (``succeeded``, ``failed``, ``cancelled``), or ``stale`` when the claim or the
        unit attempt is not this execution's (nothing written).
    """
    from optim.fit import assemble_report, plan_fit

    worker = cluster_worker()
    factory, blobs = _worker_db(config)
    started = fit_store.start_unit(factory, job_id, attempt, unit, worker=worker,
                                   lease_s=config.lease_s)
    if started is None:
        return "stale"
    if started.cancel_requested and not started.done:
        # Cancelled while it waited in the scheduler's queue: stop before reading anything.
        return _stopped(factory, job_id, attempt, "user")
    claim = fit_store.ClaimedFit(job_id, attempt)
    writer = _UnitProgressWriter(factory, job_id, attempt, unit, started.token, config,
                                 n_units=started.n_units)
    files = _fit_files(config)
    out_root = files.scratch_root(job_id)
    partial: Path | None = None
    try:
        with _UnitHeartbeat(writer):
            if started.done:
                # A worker that died assembling: the result is stored, the report is not.
                results = fit_store.unit_results(factory, job_id, attempt)
            else:
                mine, options = _unit_inputs(started.job, blobs, started.budget_s,
                                             started.run_ids)
                result, note = fit_one_unit(mine, options, unit, writer, worker)
                del mine
                results = fit_store.finish_unit(factory, job_id, attempt, unit, started.token,
                                                unit_document(result, note), lease_s=config.lease_s)
            if results is None:
                return "stale"
            if not results:
                return "unit-done"
            # The last unit: every run, for the report (inputs, plots, the load transfer).
            runs, options = _inputs(started.job, blobs, config.fit_time_budget_s)
            started_at = started.job.started_at
            elapsed = (utcnow() - started_at).total_seconds() if started_at else 0.0
            report = assemble_report(plan_fit(runs, options), [unit_result(d) for d in results],
                                     elapsed_s=elapsed,
                                     warnings=[d["note"] for d in results if d.get("note")])
            partial = files.partial(job_id)
            artifacts, report_dict = _written(report, runs, partial)
    except Exception as exc:
        return _ended_by(exc, factory, claim, writer.reason, partial, out_root)
    return _publish(factory, files, job_id, attempt, partial, report_dict, artifacts)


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
