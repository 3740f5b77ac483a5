"""The Dask executor: fits on a Dask distributed cluster, one unit per load case.

Chosen by ``HITCHFIT_DASK_SCHEDULER`` (a scheduler address; ``hitchfit serve --dask-scheduler``).
For a claimed fit, :meth:`DaskExecutor.submit` has :func:`app.worker.plan_units` read the fit's
runs, plan its load cases and write one unit row each (with its share of the time budget), then
submits :func:`app.worker.execute_unit` once per unit with ``fire_and_forget`` and a key naming
the fit, its claim and the unit. Only ids and a :class:`app.worker.WorkerConfig` travel through
the scheduler: each worker reads the runs' bytes from the shared store and checks their sha256.

The job table, not the scheduler, is the truth. A unit writes its progress, result and outcome
to the database itself, and renews its fit's lease as it goes, so a server that dies leaves its
fits running on the cluster; the one that stores the last result assembles the report. What the
scheduler does for us: re-running a unit whose worker died (up to
``distributed.scheduler.allowed-failures``; then the future fails with ``KilledWorker``, which
becomes :class:`~app.executors.UnitLost` and the fit's error). What it cannot do (a lost scheduler
loses every queued and running task) the leases cover: the submitting server sees its futures
cancelled (:class:`~app.executors.ClusterLost`: the fit goes back to the queue), or, dead itself,
stops renewing the lease, and a reaper queues the fit again.

Before it sends anything the executor compares the hitchfit, numpy, dask and distributed versions
(and Python's) of this process with every worker's, and refuses a cluster that differs
(:meth:`DaskExecutor.ready`, shown by ``GET /health``); fits stay queued meanwhile.

This module is also the workers' preload (``hitchfit worker`` passes ``--preload
app.executors.dask``): :func:`dask_setup` prepares each worker process as the local pool prepares
its processes.
"""

from __future__ import annotations

import logging
import os
import platform
import threading
from concurrent.futures import Future
from importlib import metadata
from pathlib import Path
from typing import Any

from app.executors import ClusterLost, ExecutorUnavailable, UnitLost, WorkUnit
from app.worker import WorkerConfig, execute_unit, plan_units, warm_worker

__all__ = ["ClusterRefused", "DaskExecutor", "compare_versions", "dask_setup", "fit_on_cluster",
           "security_from", "unit_key_prefix", "versions"]

log = logging.getLogger("hitchfit.jobs")

VERSIONED = ("hitchfit", "numpy", "dask", "distributed")
"""Packages whose versions must agree between the server and every worker: the unit's code and
the arrays it computes with (Python's own version is compared too)."""


def _collect_failed_clients() -> None:
    """Collect now a ``Client`` whose construction failed (called once its exception, whose
    traceback holds it, is gone). Left to a later garbage collection, its ``__del__`` closes it
    from wherever that collection runs; inside Dask's own loop start-up (a ``LocalCluster``
    being made) that close waits on the lock the start-up holds, for ever (seen in the tests)."""
    import gc

    gc.collect()


def _connect(address: str, security: Any, timeout_s: float, name: str) -> tuple[Any, str | None]:
    """A ``Client`` of the scheduler at ``address``, or ``(None, why not)`` (unreachable, or TLS
    asked for and not configured), for the server's executor and a batch fit alike."""
    from distributed import Client

    failure = None
    try:
        return Client(address, security=security, timeout=timeout_s, set_as_default=False,
                      name=name), None
    except Exception as exc:  # the TLS case raises TypeError
        failure = f"cannot reach the Dask scheduler at {address}: {str(exc).strip() or type(exc).__name__}"
    # Out of the except block: its traceback, which holds the failed Client, is gone.
    _collect_failed_clients()
    return None, failure


def unit_key_prefix(fit_id: str, attempt: int) -> str:
    """The start of the Dask keys of claim ``attempt``'s units of fit ``fit_id`` (the unit's
    index follows)."""
    return f"hitchfit-fit-{fit_id}-claim-{attempt}-unit-"


def versions() -> dict[str, str]:
    """This process's versions of :data:`VERSIONED` and Python (run on the workers too)."""
    out = {"python": ".".join(platform.python_version_tuple()[:2])}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _describe_versions(v: dict[str, str]) -> str:
    return ", ".join(f"{k} {v.get(k, '?')}" for k in ("hitchfit", "numpy", "dask", "distributed",
                                                     "python"))


def security_from(ca: str | os.PathLike | None, cert: str | os.PathLike | None,
                  key: str | os.PathLike | None):
    """Dask's ``Security`` for TLS to the scheduler, or ``None`` when no file is set.

    Raises
    ------
    ValueError
        Only some of the three files are set.
    """
    given = {"HITCHFIT_DASK_TLS_CA": ca, "HITCHFIT_DASK_TLS_CERT": cert,
             "HITCHFIT_DASK_TLS_KEY": key}
    if not any(given.values()):
        return None
    missing = [name for name, value in given.items() if not value]
    if missing:
        raise ValueError(f"TLS to the Dask scheduler needs all of HITCHFIT_DASK_TLS_CA, _CERT and "
                         f"_KEY; missing {', '.join(missing)}")
    from distributed.security import Security

    return Security(tls_ca_file=str(ca), tls_client_cert=str(cert), tls_client_key=str(key),
                    require_encryption=True)


def dask_setup(worker: Any = None) -> None:
    """The workers' preload: the environment and imports of a hitchfit worker process (the
    local pool's ``init_worker`` and ``warm_worker``)."""
    for name, value in {"MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                        "OPENBLAS_NUM_THREADS": "1"}.items():
        os.environ.setdefault(name, value)
    # Imports pyswarms under optim.pso's guard, so it cannot reconfigure the worker's logging;
    # and the readers and stores a unit uses, as the local pool's fork server preloads them.
    warm_worker()
    import app.run_store  # noqa: F401
    import model.formats  # noqa: F401


def compare_versions(client: Any, workers: frozenset[str] | list[str], address: str,
                     mine: dict[str, str]) -> tuple[str | None, dict[str, dict[str, str]]]:
    """Every worker's :func:`versions` against ``mine``: why the cluster is refused (``None``
    when all agree), and the versions seen."""
    theirs = client.run(versions, workers=list(workers), on_error="return")
    seen: dict[str, dict[str, str]] = {}
    for addr in sorted(theirs):
        v = theirs[addr]
        if isinstance(v, BaseException):
            return f"Dask worker {addr} cannot run hitchfit: {type(v).__name__}: {v}", seen
        seen[addr] = dict(v)
        if dict(v) != mine:
            why = (f"refusing to send fits to the Dask cluster at {address}: worker {addr} runs "
                   f"{_describe_versions(v)}, this process {_describe_versions(mine)}; run the "
                   "same versions everywhere (one image for the server, scheduler and workers)")
            log.error("%s", why)
            return why, seen
    return None, seen


class DaskExecutor:
    """Fits on the Dask cluster at ``address`` (see the module docstring).

    Parameters
    ----------
    config
        What the units need (database URL, data directory = the shared store, lease).
    address
        The scheduler, e.g. ``tcp://10.0.0.5:8786`` (``tls://`` with ``security``).
    security
        :func:`security_from` for TLS, else ``None``.
    max_fits
        Fits this server keeps on the cluster at once; default the cluster's threads.
    """

    detached = True

    def __init__(self, config: WorkerConfig, address: str, *, security: Any = None,
                 max_fits: int | None = None, connect_timeout_s: float = 10.0):
        self.config = config
        self.address = address
        self.security = security
        self.max_fits = max_fits
        self.connect_timeout_s = connect_timeout_s
        self._client: Any = None
        self._lock = threading.Lock()
        self._checked: tuple[frozenset[str], str | None] | None = None
        self._error: str | None = None
        self._worker_versions: dict[str, dict[str, str]] = {}

    # connection
    def _connect(self) -> Any:
        with self._lock:
            if self._client is not None and self._client.status == "running":
                return self._client
            old, self._client = self._client, None
            if old is not None:
                self._close(old)
            client, failure = _connect(self.address, self.security, self.connect_timeout_s,
                                       "hitchfit-server")
            if failure is not None:
                self._error = failure
                raise ExecutorUnavailable(failure)
            self._client = client
            self._checked = None
            return self._client

    @staticmethod
    def _close(client: Any) -> None:
        try:
            client.close(timeout=5)
        except Exception as exc:  # closing a client whose scheduler is gone may fail any way
            log.debug("closing the Dask client: %s", exc)

    def start(self) -> None:
        try:
            self._connect()
        except ExecutorUnavailable as exc:
            # Not fatal: the server starts, /health says why, fits wait queued until it works.
            log.error("%s; fits stay queued until it answers", exc)

    def _workers(self, client: Any) -> dict[str, Any]:
        return dict(client.scheduler_info(n_workers=-1).get("workers", {}))

    @property
    def capacity(self) -> int:
        if self.max_fits is not None:
            return self.max_fits
        client = self._client
        if client is None or client.status != "running":
            return 1
        try:
            threads = sum(int(w.get("nthreads", 1)) for w in self._workers(client).values())
        except Exception:
            return 1
        return max(1, threads)

    # readiness: workers and versions
    def ready(self) -> str | None:
        try:
            client = self._connect()
        except ExecutorUnavailable as exc:
            return str(exc)
        try:
            workers = frozenset(self._workers(client))
            if not workers:
                self._error = f"no Dask worker is connected to the scheduler at {self.address}"
                return self._error
            if self._checked is None or self._checked[0] != workers:
                self._checked = (workers, self._compare(client, workers))
        except (OSError, TimeoutError) as exc:
            self._error = f"the Dask scheduler at {self.address} does not answer: {exc}"
            return self._error
        self._error = self._checked[1]
        return self._error

    @staticmethod
    def local_versions() -> dict[str, str]:
        """This server's versions (:func:`versions`), which every worker's must equal."""
        return versions()

    def _compare(self, client: Any, workers: frozenset[str]) -> str | None:
        why, self._worker_versions = compare_versions(client, workers, self.address,
                                                      self.local_versions())
        return why

    # units
    def submit(self, unit: WorkUnit) -> Future[str]:
        if unit.load_case is not None:
            raise ValueError("the Dask executor splits whole fits into their load cases itself")
        client = self._connect()
        todo = plan_units(unit.fit_id, unit.attempt, self.config,
                          parallel=self._threads(client))
        if isinstance(todo, str):  # recorded (refused inputs) or not ours any more
            done: Future[str] = Future()
            done.set_result(todo)
            return done
        from distributed import fire_and_forget

        futures = []
        try:
            for i in todo:
                fut = client.submit(execute_unit, unit.fit_id, unit.attempt, i, self.config,
                                    key=f"{unit_key_prefix(unit.fit_id, unit.attempt)}{i}",
                                    pure=False)
                # Runs even if this server, and with it its client, goes away.
                fire_and_forget(fut)
                futures.append(fut)
        except (OSError, TimeoutError, RuntimeError) as exc:
            raise ExecutorUnavailable(f"the Dask scheduler at {self.address} refused the fit's "
                                      f"units: {exc}") from exc
        return self._combine(list(zip(todo, futures, strict=True)))

    def _threads(self, client: Any) -> int:
        try:
            return max(1, sum(int(w.get("nthreads", 1)) for w in self._workers(client).values()))
        except Exception:
            return 1

    def _combine(self, futures: list[tuple[int, Any]]) -> Future[str]:
        """One future for the fit: its status once every unit ended, or the first unit's
        failure to run."""
        out: Future[str] = Future()
        out.set_running_or_notify_cancel()
        lock = threading.Lock()
        statuses: list[str] = []

        def one(index: int, fut: Any) -> None:
            error: BaseException | None = None
            status = None
            try:
                if fut.status == "cancelled":
                    error = ClusterLost(f"lost the Dask scheduler at {self.address} while load "
                                        f"case {index + 1} of the fit was on the cluster")
                elif fut.status == "error":
                    exc = fut.exception()
                    if type(exc).__name__ == "KilledWorker":
                        error = UnitLost(
                            f"load case {index + 1} of the fit was lost with its Dask worker "
                            "each time it was run (the worker was killed or ran out of memory?); "
                            "try fewer particles or runs, and see the workers' logs")
                    else:
                        error = exc
                else:
                    status = fut.result()
            except Exception as exc:  # the cluster went away while we asked
                error = ClusterLost(f"lost the Dask scheduler at {self.address}: {exc}")
            with lock:
                if out.done():
                    return
                if error is not None:
                    out.set_exception(error)
                    return
                statuses.append(status)
                if len(statuses) == len(futures):
                    final = [s for s in statuses if s not in ("unit-done", "stale")]
                    out.set_result(final[0] if final else (statuses[0] if statuses else "stale"))

        for i, fut in futures:
            fut.add_done_callback(lambda f, i=i: one(i, f))
        if not futures:
            out.set_result("stale")
        return out

    def broken(self, exc: BaseException) -> bool:
        return isinstance(exc, ExecutorUnavailable)

    def restart(self) -> None:
        try:
            self._connect()
        except ExecutorUnavailable as exc:
            log.error("%s", exc)

    def shutdown(self, *, terminate: bool) -> None:
        # The units run on without us (detached); only the connection is closed.
        with self._lock:
            client, self._client = self._client, None
        if client is not None:
            self._close(client)

    def where(self) -> str:
        return f"Dask cluster at {self.address}"

    def live(self, claims: list[Any]) -> set[Any]:
        """Those of ``claims`` (:class:`~app.fit_store.ClaimedFit` s of any replica) that still
        have units on the cluster, queued or running: their fits are not lost, whoever
        submitted them (the units renew the lease once they run, and record the outcome)."""
        if not claims:
            return set()
        client = self._client
        if client is None or client.status != "running":
            return set()
        prefixes = {unit_key_prefix(c.id, c.attempt): c for c in claims}

        def on_scheduler(prefixes: list[str], dask_scheduler: Any = None) -> list[str]:
            # Pickled by value (a local function): the scheduler need not import hitchfit.
            keys = [k for k in dask_scheduler.tasks if isinstance(k, str)]
            return [p for p in prefixes if any(k.startswith(p) for k in keys)]

        try:
            found = client.run_on_scheduler(on_scheduler, list(prefixes))
        except Exception as exc:  # the scheduler is away: nothing is known to live
            log.warning("cannot ask the Dask scheduler at %s for queued units: %s",
                        self.address, exc)
            return set()
        return {prefixes[p] for p in found}

    def describe(self) -> dict[str, Any]:
        client = self._client
        workers: list[str] = []
        if client is not None and client.status == "running":
            try:
                workers = sorted(self._workers(client))
            except Exception as exc:
                self._error = f"the Dask scheduler at {self.address} does not answer: {exc}"
        return {"backend": "dask", "scheduler": self.address, "workers": len(workers),
                "worker_addresses": workers, "versions": self.local_versions(),
                "worker_versions": {a: v for a, v in self._worker_versions.items() if a in workers},
                "ok": self._error is None and client is not None and bool(workers),
                "error": self._error}


# -- batch fits (hitchfit fit --dask-scheduler) -----------------------------------------------

class ClusterRefused(RuntimeError):
    """A batch fit cannot use the cluster (unreachable, no workers, versions that differ)."""


def _batch_unit(sources: list[tuple[str, dict[str, Any], str]], channel_map: dict[str, str],
                options: Any, index: int, topic: str, interval_s: float) -> dict[str, Any]:
    """One load case of a batch fit, on a worker: read the runs from the shared files (each
    checked against the sha256 the submitter read), fit unit ``index``, return its document."""
    import time

    from app.worker import cluster_worker, fit_one_unit, unit_document
    from model.formats import read_run
    from optim.fit import FitInputError

    worker = cluster_worker()
    runs = []
    for path, kwargs, sha in sources:
        run = read_run(Path(path), channel_map=channel_map or None, **kwargs)
        if run.sha256 != sha:
            raise FitInputError(f"{path}: the bytes worker {worker} reads (sha256 {run.sha256}) "
                                f"are not those the fit read (sha256 {sha}); the workers must "
                                "see the same files as the command")
        runs.append(run)
    last = [0.0]

    def callback(p) -> None:
        now = time.monotonic()
        if now - last[0] >= interval_s or p.stage == "done":
            last[0] = now
            try:
                from distributed import get_worker

                get_worker().log_event(topic, {"unit": index, "progress": p.to_dict()})
            except ValueError:  # not on a worker (called directly)
                pass

    result, note = fit_one_unit(runs, options, index, callback, worker)
    return unit_document(result, note)


def fit_on_cluster(runs: list[Any], sources: list[tuple[str, dict[str, Any]]], options: Any,
                   address: str, *, channel_map: dict[str, str] | None = None,
                   security: Any = None, callback: Any = None, wait_for_workers_s: float = 60.0,
                   connect_timeout_s: float = 10.0):
    """:func:`optim.fit.fit_runs` with each load case a task on the Dask cluster at ``address``.

    ``runs`` were read here from ``sources`` (``(path, read_run kwargs)`` each, in the same
    order); the workers read the same paths (a directory every worker sees) and refuse bytes
    whose sha256 differs. Same seed, same report: the units are the engine's own
    (:func:`optim.fit.fit_unit`), assembled by :func:`optim.fit.assemble_report`.

    Raises
    ------
    ClusterRefused
        The scheduler cannot be reached, has no workers, or runs other versions.
    FitInputError, model.errors.RunFormatError
        As :func:`optim.fit.fit_runs`; also a worker that reads other bytes.
    """
    import dataclasses
    import time
    import uuid

    from app.worker import budget_shares, unit_result
    from optim.fit import assemble_report, plan_fit
    from optim.result import FitProgress

    t0 = time.perf_counter()
    plan = plan_fit(runs, options)
    client, failure = _connect(address, security, connect_timeout_s, "hitchfit-fit")
    if failure is not None:
        raise ClusterRefused(failure)
    try:
        try:
            client.wait_for_workers(1, timeout=wait_for_workers_s)
        except TimeoutError:
            raise ClusterRefused(f"no Dask worker connected to the scheduler at {address} within "
                                 f"{wait_for_workers_s:g} s; start some with hitchfit worker "
                                 f"{address}") from None
        workers = frozenset(client.scheduler_info(n_workers=-1)["workers"])
        why, _ = compare_versions(client, workers, address, versions())
        if why:
            raise ClusterRefused(why)
        threads = max(1, sum(int(w.get("nthreads", 1)) for w in
                             client.scheduler_info(n_workers=-1)["workers"].values()))
        shares = budget_shares(plan, options.time_budget_s, threads)
        weights = [float(plan.unit_work(i)[0]) for i in range(plan.n_units)]
        fractions = [0.0] * plan.n_units
        lock = threading.Lock()
        topic = f"hitchfit-fit-{uuid.uuid4().hex}"

        def on_event(event: Any) -> None:
            _, msg = event
            with lock:
                d = dict(msg["progress"])
                d.update(load_case=int(msg["unit"]), n_load_cases=plan.n_units)
                fractions[int(msg["unit"])] = float(d.get("fraction", 0.0))
                d["fraction"] = sum(w * f for w, f in zip(weights, fractions, strict=True)) \
                    / (sum(weights) or 1.0)
                d["elapsed_s"] = time.perf_counter() - t0
                if callback is not None:
                    callback(FitProgress(**{k: v for k, v in d.items()
                                            if k in FitProgress.__dataclass_fields__}))

        if callback is not None:
            client.subscribe_topic(topic, on_event)
        by_run = {id(r): (str(Path(p).resolve()), dict(kw), r.sha256)
                  for (p, kw), r in zip(sources, runs, strict=True)}
        futures = []
        for i in range(plan.n_units):
            # Each task reads only its load case's runs (the model across payloads, the last
            # unit when the fit has one, reads them all); weights of the others are theirs.
            members = plan.unit_runs(i)
            names = {r.name for r in members}
            opts = dataclasses.replace(options, time_budget_s=shares[i], weights={
                k: v for k, v in options.weights.items() if k in names})
            if i < len(plan.groups):
                opts = dataclasses.replace(opts, payload_model="per-load-case")
            futures.append(client.submit(_batch_unit, [by_run[id(r)] for r in members],
                                         dict(channel_map or {}), opts, i, topic, 0.2,
                                         key=f"{topic}-unit-{i}", pure=False))
        try:
            docs = client.gather(futures)
        except BaseException as exc:
            client.cancel(futures)
            if type(exc).__name__ == "KilledWorker":
                raise ClusterRefused("a load case of the fit was lost with its Dask worker each "
                                     "time it was run (killed, or out of memory?); see the "
                                     "workers' logs") from None
            raise
        if callback is not None:
            client.unsubscribe_topic(topic)
    finally:
        client.close()
    return assemble_report(plan, [unit_result(d) for d in docs],
                           elapsed_s=time.perf_counter() - t0,
                           warnings=[d["note"] for d in docs if d.get("note")])

