"""Output-error fitting: the coefficients that make the closed loop reproduce the record best.

An equation-error fit scores the hitch model on the recorded motion; in use the model's own force
moves the tractor (:mod:`model.closed_loop`), errors feed back, and the coefficients best in the
loop are not the least-squares ones. This module searches them with the particle swarm
(:func:`optim.pso.minimize`, pyswarms' machinery) on the closed-loop cost::

    J(theta) = sqrt( sum_r w_r sum_k [ (F_loop - F_meas)^2 + s^2 (v_loop - v_meas)^2 ] / sum_r w_r n_r )

over the load case's runs that carry the loop's inputs (``w_r`` the run weights, the samples
those of the fit's window, ``s`` the fit option ``output_error_speed_weight`` in N per m/s, 0 by
default), the whole swarm in one :func:`model.closed_loop.simulate_loop` call per iteration.

- **Seeded with the equation-error optimum**: it is one particle of the swarm, and the search box
  is the equation-error fit's own (centred on its least-squares values, so the rest of the swarm
  starts around it).
- **Never worse in the loop**: the swarm's best is kept only when its cost is below the
  equation-error coefficients'; otherwise those are kept (``improved`` False).
- **Unstable particles are rejected**: a particle whose loop is unstable on any run (diverged, no
  mass, no convergence: :data:`model.closed_loop.REASONS`) costs infinity, and each rejection is
  counted by the reason of its first unstable run.
- **One restart**: each evaluation is a closed-loop simulation of every run, the seeded restart is
  the one that matters (it starts from the equation-error optimum), and further unseeded
  restarts would multiply the time by their number for a search the seed already anchors.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.closed_loop import REASONS, LoopInputs, simulate_loop
from model.hitch import HitchModel
from model.run import Run
from optim import pso
from optim.objective import ParameterLayout

__all__ = ["LoopCost", "OutputErrorFit", "fit_output_error"]


class LoopCost:
    """The closed-loop cost of a swarm, ``(P, n_free) -> (P,)``, counting rejected particles.

    Parameters
    ----------
    model, layout
        The model and which of its parameters are free (the fixed ones in place).
    inputs, runs
        :func:`model.closed_loop.prepare_loop` of ``runs`` (the runs that carry its inputs).
    window_s
        The fit's window relative to brake onset (``None``: whole runs).
    weights
        Run name -> weight (default 1).
    speed_weight
        N per m/s of speed error (0: F_xh alone).
    """

    def __init__(self, model: HitchModel, layout: ParameterLayout, inputs: LoopInputs,
                 runs: Sequence[Run], *, window_s: tuple[float | None, float | None] | None = None,
                 weights: Mapping[str, float] | None = None, speed_weight: float = 0.0) -> None:
        self.model, self.layout, self.inputs = model, layout, inputs
        self.speed_weight = float(speed_weight)
        weights = weights or {}
        w = np.zeros((inputs.n_runs, inputs.n_max))
        for i, run in enumerate(runs):
            mask = (np.ones(run.n_samples, dtype=bool) if window_s is None
                    else run.window(*window_s))
            w[i, : run.n_samples] = mask * float(weights.get(run.name, 1.0))
        total = float(w.sum())
        if total <= 0:
            raise ValueError("no sample of the looped runs is inside the fit's window with a "
                             "positive weight")
        self.sample_weight = w / total
        self.rejected: Counter[str] = Counter()
        self.evaluations = 0
        self.calls = 0
        self.seconds = 0.0

    def costs(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Costs of full parameter vectors ``(P, n_params)`` and, per particle, the index into
        :data:`model.closed_loop.REASONS` of why it was rejected (0: it was not)."""
        t0 = time.perf_counter()
        res = simulate_loop(self.inputs, self.model, theta)
        sig = self.inputs.signals
        ef = res.hitch_fx_N - sig["hitch_fx"][None]
        sq = ef * ef
        if self.speed_weight:
            ev = res.speed_mps - sig["speed"][None]
            sq = sq + self.speed_weight**2 * ev * ev
        with np.errstate(over="ignore", invalid="ignore"):
            cost = np.sqrt(np.einsum("prn,rn->p", sq, self.sample_weight))
        stable = res.stable.all(axis=1)
        # the reason of each unstable particle's first unstable run (earliest in time)
        at = np.where(res.stable, np.inf, res.unstable_at_s)
        first = np.argmin(at, axis=1)
        why = np.where(stable, 0, res.reason[np.arange(res.reason.shape[0]), first])
        cost = np.where(stable & np.isfinite(cost), cost, np.inf)
        self.seconds += time.perf_counter() - t0
        return cost, why

    def __call__(self, theta_free: np.ndarray) -> np.ndarray:
        theta = self.layout.full(np.atleast_2d(theta_free))
        cost, why = self.costs(theta)
        self.calls += 1
        self.evaluations += int(cost.size)
        for code in why[why > 0]:
            self.rejected[REASONS[int(code)]] += 1
        return cost


@dataclass
class OutputErrorFit:
    """Outcome of :func:`fit_output_error`.

    Attributes
    ----------
    theta
        ``(n_params,)`` the coefficients kept: the swarm's best, or the equation-error ones when
        the swarm did not beat them.
    theta_equation_error
        The equation-error coefficients it was seeded with.
    improved
        Whether the swarm's best beat them in the loop.
    cost_equation_error, cost_output_error
        Closed-loop cost (N) of the equation-error and of the kept coefficients (``inf`` for an
        unstable loop); ``cost_output_error <= cost_equation_error`` always.
    iterations, evaluations
        Swarm iterations and particle evaluations (the seed's own included).
    rejected
        Reason -> how many particle evaluations were rejected for an unstable loop.
    equation_error_unstable
        The reason the equation-error coefficients' loop is unstable (``None``: stable).
    swarm
        The swarm's record.
    runs
        The runs in the cost.
    speed_weight
        The cost's weight on the speed error (N per m/s).
    bounds
        Free parameter -> the box searched.
    elapsed_s, loop_s
        Wall time, and the part spent in the closed loop.
    """

    theta: np.ndarray
    theta_equation_error: np.ndarray
    improved: bool
    cost_equation_error: float
    cost_output_error: float
    iterations: int
    evaluations: int
    rejected: dict[str, int]
    equation_error_unstable: str | None
    swarm: pso.SwarmResult
    runs: list[str]
    speed_weight: float
    bounds: dict[str, list[float]] = field(default_factory=dict)
    elapsed_s: float = 0.0
    loop_s: float = 0.0

    def to_dict(self, names: Sequence[str]) -> dict[str, Any]:
        """The report's ``output_error`` entry (JSON-safe: an infinite cost is ``None``)."""
        def num(x: float) -> float | None:
            return float(x) if math.isfinite(x) else None

        return {
            "available": True,
            "reason": None,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "rejected": dict(self.rejected),
            "cost_equation_error": num(self.cost_equation_error),
            "cost_output_error": num(self.cost_output_error),
            "improvement_pct": (
                num((self.cost_equation_error - self.cost_output_error)
                    / self.cost_equation_error * 100.0)
                if math.isfinite(self.cost_equation_error) and self.cost_equation_error > 0
                else None),
            "improved": self.improved,
            "equation_error_unstable": self.equation_error_unstable,
            "equation_error_parameters": {n: float(v) for n, v in
                                          zip(names, self.theta_equation_error, strict=True)},
            "runs": list(self.runs),
            "speed_weight_N_per_mps": self.speed_weight,
            "particles": int(self.swarm.options.get("particles", 0)) or None,
            "stop_reason": self.swarm.stop_reasons[0] if self.swarm.stop_reasons else None,
            "history": [num(c) for c in self.swarm.history[0]] if self.swarm.history else [],
            "bounds": dict(self.bounds),
            "elapsed_s": self.elapsed_s,
            "loop_s": self.loop_s,
        }


def fit_output_error(
    model: HitchModel,
    layout: ParameterLayout,
    theta_equation_error: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    inputs: LoopInputs,
    runs: Sequence[Run],
    *,
    particles: int = 40,
    iterations: int = 200,
    seed: int = 0,
    ftol: float = 1e-5,
    stall_iterations: int = 20,
    time_budget_s: float | None = None,
    callback=None,
    window_s: tuple[float | None, float | None] | None = None,
    weights: Mapping[str, float] | None = None,
    speed_weight: float = 0.0,
) -> OutputErrorFit:
    """PSO over the free coefficients on the closed-loop cost, seeded with the equation-error
    optimum (see the module docstring).

    Parameters
    ----------
    model, layout
        The model and its free parameters.
    theta_equation_error
        ``(n_params,)`` the equation-error coefficients.
    lower, upper
        ``(n_params,)`` the box searched (its free entries are used; the equation-error fit's).
    inputs, runs
        The loop's inputs and the runs they were prepared from.
    particles, iterations, seed, ftol, stall_iterations, time_budget_s, callback
        As :func:`optim.pso.minimize` (one restart).
    window_s, weights, speed_weight
        As :class:`LoopCost`.

    Returns
    -------
    OutputErrorFit
    """
    t0 = time.perf_counter()
    theta_ee = np.asarray(theta_equation_error, dtype=np.float64)
    free = layout.free
    cost_fn = LoopCost(model, layout, inputs, runs, window_s=window_s, weights=weights,
                       speed_weight=speed_weight)
    ee_cost_arr, ee_why = cost_fn.costs(theta_ee[None, :])
    ee_cost = float(ee_cost_arr[0])
    lo = np.asarray(lower, dtype=np.float64)[free].copy()
    hi = np.asarray(upper, dtype=np.float64)[free].copy()
    # the seed must be a particle, so the box holds it
    lo = np.minimum(lo, theta_ee[free])
    hi = np.maximum(hi, theta_ee[free])
    swarm = pso.minimize(cost_fn, lo, hi, particles=particles, iterations=iterations,
                         restarts=1, seed=seed, ftol=ftol, stall_iterations=stall_iterations,
                         time_budget_s=time_budget_s, callback=callback,
                         seed_points=theta_ee[free][None, :])
    swarm.options["particles"] = int(particles)
    best = layout.full(swarm.x)
    best_cost = float(cost_fn.costs(best[None, :])[0][0])
    improved = best_cost < ee_cost
    theta = best if improved else theta_ee.copy()
    return OutputErrorFit(
        theta=theta, theta_equation_error=theta_ee, improved=bool(improved),
        cost_equation_error=ee_cost, cost_output_error=best_cost if improved else ee_cost,
        iterations=int(sum(swarm.iterations)), evaluations=cost_fn.evaluations + 2,
        rejected=dict(cost_fn.rejected),
        equation_error_unstable=None if ee_why[0] == 0 else REASONS[int(ee_why[0])],
        swarm=swarm, runs=[r.name for r in runs], speed_weight=float(speed_weight),
        bounds={layout.names[i]: [float(lo[j]), float(hi[j])] for j, i in enumerate(free)},
        elapsed_s=time.perf_counter() - t0, loop_s=cost_fn.seconds,
    )
