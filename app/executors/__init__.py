"""Where fits run: the small interface between the runner and what executes a unit of work.

:class:`app.runner.JobRunner` decides *what* runs (it claims fits from :mod:`app.fit_store`);
an :class:`Executor` decides *where*. A unit is one fit today (:class:`WorkUnit` with
``load_case=None``: the whole fit, as for fits whose load cases are coupled); the field is there
so that an executor that spreads a fit's load cases over machines can take them one by one. The
worker side of a unit is :func:`app.worker.execute_fit`; it reports progress and reads the cancel
flag through the fit store, so cancelling needs nothing from the executor but, past a grace
period, :meth:`Executor.shutdown` with ``terminate=True``. The runner, not the executor, holds
the unit's lease (its heartbeat renews it); the unit carries the claim's ``attempt``, so a unit
that outlives its claim (its server presumed dead, the fit claimed again) writes nothing.

A second executor is one new module here implementing :class:`Executor` (docs/app-modules.md
follows one fit through the runner, the executor and the worker): :mod:`app.executors.dask`
sends a fit's load cases to a Dask cluster. Its units are *detached*: they record their fit's
outcome and keep its lease alive themselves, so a server that stops (or dies) leaves them
running, and its runner neither stops them nor gives their fits back on a graceful shutdown.
"""

from __future__ import annotations

from concurrent.futures import Future
from dataclasses import dataclass
from typing import Protocol

__all__ = ["ClusterLost", "Executor", "ExecutorUnavailable", "UnitLost", "WorkUnit"]


@dataclass(frozen=True)
class WorkUnit:
    """One piece of work: fit ``fit_id``, or only its load case ``load_case``, under claim
    ``attempt`` (the fencing token the worker passes with every write it makes)."""

    fit_id: str
    attempt: int
    load_case: int | None = None


class ExecutorUnavailable(Exception):
    """The executor cannot take work now (its workers cannot start, or died); the runner
    retries with a growing pause."""


class ClusterLost(ExecutorUnavailable):
    """A unit's outcome is unknown because this server lost its cluster (the scheduler went
    away or the connection to it dropped): the runner gives the fit back to the queue."""


class UnitLost(Exception):
    """A unit was lost with its worker more often than the cluster retries it; the message
    says which and why, and becomes the fit's error."""


class Executor(Protocol):
    """Runs :class:`WorkUnit` s somewhere and says how they ended."""

    capacity: int
    """How many units may run at once."""

    detached: bool
    """Whether units run on without this server (they record their fit's outcome and renew
    its lease); optional, default ``False``."""

    def start(self) -> None:
        """Get ready to take work (start processes, connect to a cluster)."""

    def submit(self, unit: WorkUnit) -> Future[str]:
        """Start ``unit``; the future's result is the fit's final status as the worker wrote it
        (an exception: the unit's worker died or the executor broke).

        Raises
        ------
        ExecutorUnavailable
            The unit could not be started.
        """

    def broken(self, exc: BaseException) -> bool:
        """Whether a unit's exception means the executor itself is broken (restart it)."""

    def restart(self) -> None:
        """Replace broken workers."""

    def shutdown(self, *, terminate: bool) -> None:
        """Stop; with ``terminate`` also the units still running (they ignored their cancel)."""

    def where(self) -> str:
        """Where units run, for logs."""

    def ready(self) -> str | None:
        """``None`` when units can be sent now; else why not (no workers, mismatched versions),
        and the runner leaves the fits queued. Optional: an executor without it is ready."""

    def live(self, claims: list) -> set:
        """Those of ``claims`` (any replica's, their leases expired) whose units are still
        queued or running where this executor sends them: the reaper extends their leases
        instead of taking them for lost. Optional (detached executors only)."""

    def describe(self) -> dict:
        """The executor for ``GET /health``: ``backend``, ``scheduler``, ``workers``,
        ``versions``, ``ok``, ``error``. Optional."""
