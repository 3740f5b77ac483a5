"""Where a fit's time went: wall seconds per stage, each second counted once.

A :class:`Stopwatch` times nested stages (``with clock.stage("swarms"): ...``); a stage's time
excludes the stages nested in it, so the stages of a record add up to its total (the rest is
``other``). The stages a fit reports (``LoadCaseFit.timings``, ``FitReport.timings``):

``reading``
    Reading the run files (measured by the caller that reads them: the command line, the worker).
``statistics``
    Building the per-run statistics of linear models (:mod:`optim.statistics`), or a nonlinear
    model's simulator: the only steps besides reading that touch every sample.
``swarms``
    The particle swarms (all restarts, of the primary fit, the folds and the compared models).
``polish``
    The local refinement, the least-squares oracle, the standard errors and the certificate.
``metrics``
    The one pass over the samples for the primary fit's per-run scores.
``cross_validation``, ``comparison``
    The rest of the leave-one-speed-out folds and of the compared models (setting them up,
    scoring the held-out runs), without their swarms, polish and statistics.
``closed_loop``
    The closed loop of every fitted model (primary and compared) on the load case's runs, and
    its scores (:mod:`optim.closed_loop_metrics`), outside any swarm.
``output_error``
    The output-error swarm on the closed-loop cost (:mod:`optim.output_error`; fit option
    ``objective="output-error"``), and the open-loop scores of its coefficients.
``writing``
    Writing the report's files (:func:`optim.report.write_report`; ``report.json`` is written
    last and cannot time itself).
``other``
    What none of these covers; ``total`` the wall time of the whole.
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager

__all__ = ["STAGES", "Stopwatch", "add_up"]

STAGES = ("reading", "statistics", "swarms", "polish", "metrics", "cross_validation",
          "comparison", "closed_loop", "output_error", "writing")
"""The stages, in the order the report shows them (then ``other`` and ``total``)."""


class Stopwatch:
    """Exclusive wall time per stage (not thread-safe: one per unit of work)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._stack: list[list[float]] = []  # per open stage: [start, time of nested stages]

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        self._stack.append([t0, 0.0])
        try:
            yield
        finally:
            _, nested = self._stack.pop()
            spent = time.perf_counter() - t0
            self.seconds[name] = self.seconds.get(name, 0.0) + spent - nested
            if self._stack:
                self._stack[-1][1] += spent

    def record(self, total_s: float) -> dict[str, float]:
        """The stages timed so far, ``other`` (``total_s`` less their sum) and ``total``."""
        out = {k: float(v) for k, v in self.seconds.items()}
        out["other"] = max(0.0, float(total_s) - sum(out.values()))
        out["total"] = float(total_s)
        return out


def add_up(records: Sequence[Mapping[str, float]], total_s: float,
           **extra: float) -> dict[str, float]:
    """The sum of several records' stages plus ``extra`` stages, with ``other`` and ``total``
    recomputed for ``total_s``."""
    out: dict[str, float] = {}
    for r in records:
        for k, v in r.items():
            if k not in ("other", "total"):
                out[k] = out.get(k, 0.0) + float(v)
    for k, v in extra.items():
        out[k] = out.get(k, 0.0) + float(v)
    out["other"] = max(0.0, float(total_s) - sum(out.values()))
    out["total"] = float(total_s)
    return out
