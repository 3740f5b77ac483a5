"""The wall-time budget of a fit job and its progress reports.

A job is every swarm of a :func:`optim.fit.fit_runs` call: per load case the primary fit, each
compared model and each cross-validation fold. :class:`Job` counts their PSO iterations for the
progress callback and shares ``FitOptions.time_budget_s`` out among them as they start; a
:class:`Slot` is one swarm's share.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from optim import pso
from optim.result import FitProgress

__all__ = ["PRIMARY_BUDGET_WEIGHT", "Job", "ProgressCallback", "Slot", "UnbudgetedSlot"]

ProgressCallback = Callable[[FitProgress], "bool | None"]

PRIMARY_BUDGET_WEIGHT = 2.0
"""Share of the time budget of a load case's primary fit (the one reported) against a compared
model's or a cross-validation fold's (1)."""


@dataclass
class Slot:
    """One swarm's share of the job: its progress callback, its time budget, and its record."""

    job: Job
    stage: str
    load_case: int
    payload_kg: float | None
    model: str
    base: int
    started: float = 0.0

    @property
    def weight(self) -> float:
        return PRIMARY_BUDGET_WEIGHT if self.stage == "fit" else 1.0

    def begin(self) -> float | None:
        """The swarm starts now: its time budget (s, ``None`` without a job budget)."""
        self.started = time.perf_counter()
        return self.job.share(self.started, self.weight)

    def on_iteration(self, restart: int, iteration: int, best: float) -> bool | None:
        job = self.job
        job.done = max(job.done, self.base + restart * job.iterations + iteration)
        if job.callback is None:
            return None
        job.last = FitProgress(
            fraction=min(1.0, job.done / job.total),
            load_case=self.load_case,
            n_load_cases=job.n_load_cases,
            payload_kg=self.payload_kg,
            model=self.model,
            restart=restart,
            iteration=iteration,
            best_cost_rms_N=float(best),
            elapsed_s=time.perf_counter() - job.t0,
            n_restarts=job.restarts,
            max_iterations=job.iterations,
            stage=self.stage,
        )
        return job.callback(job.last)

    def finish(self, swarm: pso.SwarmResult) -> None:
        job = self.job
        job.done = max(job.done, self.base + job.per_swarm)
        job.swarms_left -= 1
        job.weight_left -= self.weight
        job.swarm_s += time.perf_counter() - self.started
        cut = sum(r == "time" for r in swarm.stop_reasons)
        if cut:
            job.cut.append((self.stage, self.payload_kg, self.model, cut, len(swarm.stop_reasons)))


class Job:
    """Progress over the whole job (in PSO iterations of the budgets) and the wall-time budget.

    The budget (``FitOptions.time_budget_s``) covers everything: every load case, restart,
    compared model and cross-validation fold, and the work between swarms (simulators, polish,
    oracle, metrics). Each swarm gets, when it starts, the time left after reserving for the
    work between the swarms still to come (estimated from the swarms so far), in proportion to
    its weight among the swarms still to run (:data:`PRIMARY_BUDGET_WEIGHT` for a load case's
    primary fit, the one reported, 1 for a compared model or a cross-validation fold); inside
    it, :func:`optim.pso.minimize` shares that out among its restarts the same way. Time a
    stalled swarm does not use is left to the later ones, so the first load case cannot eat the
    last one's share.
    """

    def __init__(self, callback: ProgressCallback | None, total_swarms: int, options: Any,
                 n_load_cases: int, t0: float, *, total_weight: float | None = None):
        self.callback = callback
        self.restarts = options.restarts
        self.iterations = options.iterations
        self.per_swarm = options.restarts * options.iterations
        self.total = max(1, total_swarms * self.per_swarm)
        self.done = 0
        self.n_load_cases = n_load_cases
        self.t0 = t0
        self.budget_s = options.time_budget_s
        self.swarms_total = self.swarms_left = total_swarms
        self.weight_left = float(total_swarms if total_weight is None else total_weight)
        self.swarm_s = 0.0
        self.cut: list[tuple[str, float | None, str, int, int]] = []
        self.last: FitProgress | None = None

    def swarm(self, *, stage: str, load_case: int, payload_kg: float | None, model: str) -> Slot:
        """A slot for the next swarm (:func:`optim.solve.solve` calls its ``begin``, ``on_iteration``, ``finish``)."""
        return Slot(self, stage, load_case, payload_kg, model, self.done)

    def share(self, now: float, weight: float = 1.0) -> float | None:
        """Time budget of a swarm of ``weight`` starting at ``now``."""
        if self.budget_s is None:
            return None
        left = self.t0 + self.budget_s - now
        done = self.swarms_total - self.swarms_left
        # The work outside the swarms so far, per swarm done (or started), is held back for
        # each swarm still to run: its simulator, polish, oracle and metrics.
        between = (now - self.t0 - self.swarm_s) / (done + 1)
        left -= between * self.swarms_left
        return max(left, 0.0) * min(weight / max(self.weight_left, 1e-12), 1.0)

    def complete(self, report_cost_rms_N: float | None) -> None:
        """The final callback: the whole job is done, ``fraction`` exactly 1. What it returns is
        ignored (there is nothing left to cancel)."""
        self.done = self.total
        if self.callback is None:
            return
        elapsed = time.perf_counter() - self.t0
        if self.last is None:
            final = FitProgress(fraction=1.0, load_case=max(self.n_load_cases - 1, 0),
                                n_load_cases=self.n_load_cases, payload_kg=None, model="",
                                restart=self.restarts - 1, iteration=0,
                                best_cost_rms_N=float("nan") if report_cost_rms_N is None
                                else float(report_cost_rms_N),
                                elapsed_s=elapsed, n_restarts=self.restarts,
                                max_iterations=self.iterations, stage="done")
        else:
            final = dataclasses.replace(self.last, fraction=1.0, elapsed_s=elapsed, stage="done")
        self.last = final
        self.callback(final)

    def budget_warning(self, elapsed_s: float) -> str | None:
        """The report's warning when the budget cut swarms short (``None`` when it did not)."""
        if self.budget_s is None or not self.cut:
            return None
        stages: dict[str, int] = {}
        for stage, _, _, _, _ in self.cut:
            stages[stage] = stages.get(stage, 0) + 1
        what = ", ".join(f"{n} {_STAGE_WORDS.get(stage, stage)}" for stage, n in stages.items())
        restarts = sum(c for *_, c, _ in self.cut)
        over = ""
        if elapsed_s > 1.05 * self.budget_s:
            over = (f", {elapsed_s - self.swarm_s:.3g} s of it outside the swarms (simulators, "
                    "polish, oracle, metrics), which the budget cannot cut")
        return (
            f"the time budget of {self.budget_s:g} s for the whole job cut the search short: "
            f"{restarts} restart(s) in {len(self.cut)} of {self.swarms_total} swarms stopped on "
            f"time ({what}); the job took {elapsed_s:.3g} s{over}. Their results may be above "
            "the optimum: allow more time, or fewer particles, restarts or compared models"
        )


_STAGE_WORDS = {"fit": "primary fit(s)", "compare": "compared-model fit(s)",
                "cross-validation": "cross-validation fold(s)"}


class UnbudgetedSlot:
    """A swarm's slot outside any job: no share of a time budget and no progress reports (a
    nested model's solve, which needs no swarm when linear and runs one unbudgeted otherwise; a
    solve called on its own)."""

    def begin(self) -> float | None:
        return None

    def on_iteration(self, restart: int, iteration: int, best: float) -> bool | None:
        return None

    def finish(self, swarm: pso.SwarmResult) -> None:
        return None
