"""One fit of one model to one set of runs: bounds, objective, search space, swarm, polish, oracle.

:func:`solve` is the step every fit of :func:`optim.fit.fit_runs` shares (a load case's primary
fit, a compared model, a cross-validation fold); what it returns, :class:`Solved`, is the raw
material of the report. Warnings about a solve that need only the solve itself are here too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from model.hitch import HitchModel
from model.run import Run
from optim import oracle, pso
from optim import polish as polish_mod
from optim.budget import Slot
from optim.objective import (
    LinearObjective,
    ParameterLayout,
    SeparableObjective,
    SimulatorObjective,
    build_simulator,
    make_objective,
)
from optim.result import FitInputError, PSOInfo

__all__ = ["SolveOptions", "Solved", "bound_warnings", "pso_info", "solve", "speed_groups"]


class SolveOptions(Protocol):
    """What a solve reads of the fit options (:class:`optim.fit.FitOptions` has it all)."""

    window_s: tuple[float | None, float | None] | None
    weights: Mapping[str, float]
    fixed: Mapping[str, float]
    bounds: Mapping[str, tuple[float, float]]
    method: str
    search_space: str
    particles: int
    iterations: int
    restarts: int
    seed: int
    ftol: float
    stall_iterations: int


@dataclass
class Solved:
    """Internal outcome of one fit of one model to one set of runs."""

    model: HitchModel
    layout: ParameterLayout
    sim: Any
    objective: Any
    evaluator: Any
    theta: np.ndarray
    theta_free: np.ndarray
    cost_rms_N: float
    pso_cost_rms_N: float
    swarm: pso.SwarmResult
    lower: np.ndarray
    upper: np.ndarray
    polish: polish_mod.PolishOutcome | None
    oracle: oracle.OracleResult | None
    search: np.ndarray
    log_searched: np.ndarray


def _bounds(model: HitchModel, runs: Sequence[Run], overrides: Mapping[str, tuple[float, float]]):
    lo, hi = model.default_bounds(runs)
    lo, hi = np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)
    for k, (a, b) in overrides.items():
        i = model.param_names.index(k)
        lo[i], hi[i] = float(a), float(b)
    # A regressor that is zero throughout gives a zero-width box; any value explains it equally.
    zero = ~(hi > lo)
    lo[zero], hi[zero] = lo[zero] - 1.0, hi[zero] + 1.0
    return lo, hi


def _search_space(objective, lo: np.ndarray, hi: np.ndarray, search: np.ndarray, kind: str):
    """The swarm's coordinates. Box-scaled dimensions with positive bounds more than a decade
    apart are searched by their logarithm (:func:`optim.pso.log_scaled`); whitened ones never."""
    lo_s, hi_s = lo[search], hi[search]
    if kind == "box" or isinstance(objective, SeparableObjective):
        return pso.box_space(lo_s, hi_s)
    if isinstance(objective, LinearObjective):
        return pso.whitened_space(lo_s, hi_s, objective.gram)
    # Full search of a nonlinear model: whiten the linear block by its normal matrix at the
    # middle of the nonlinear bounds (the geometric middle of log-searched ones); the nonlinear
    # parameters stay box-scaled.
    nl = objective.model.nonlinear_index
    log_nl = pso.log_scaled(lo[nl], hi[nl])
    with np.errstate(divide="ignore", invalid="ignore"):
        middle = np.where(log_nl, np.sqrt(np.abs(lo[nl] * hi[nl])), 0.5 * (lo[nl] + hi[nl]))
    mid_nl = np.where(np.isin(nl, search), middle, objective.layout.fixed_values[nl])
    pos, G = objective.linear_gram(mid_nl)
    return pso.whitened_space(lo_s, hi_s, G, pos) if pos.size else pso.box_space(lo_s, hi_s)


def solve(
    model: HitchModel,
    runs: Sequence[Run],
    options: SolveOptions,
    slot: Slot,
    *,
    polish: bool,
) -> Solved:
    try:
        sim = build_simulator(model, runs, window_s=options.window_s, weights=options.weights)
    except ValueError as exc:
        raise FitInputError(str(exc)) from None
    layout = ParameterLayout.build(model, options.fixed)
    lo, hi = _bounds(model, runs, options.bounds)
    objective = make_objective(model, sim, layout, options.method)
    if isinstance(objective, SeparableObjective):
        search = objective.search_index
        evaluator = SimulatorObjective(model, sim, layout)
    else:
        search = layout.free
        evaluator = objective
    space = _search_space(objective, lo, hi, search, options.search_space)
    swarm = pso.minimize(
        objective, lo[search], hi[search], space=space,
        particles=options.particles, iterations=options.iterations, restarts=options.restarts,
        seed=options.seed, ftol=options.ftol, stall_iterations=options.stall_iterations,
        time_budget_s=slot.begin(), callback=slot.on_iteration,
    )
    slot.finish(swarm)
    if isinstance(objective, SeparableObjective):
        theta_free = objective.assemble(swarm.x[None, :])[0]
    else:
        theta_free = swarm.x
    log_searched = search[space.log_mask]
    polished = None
    if polish:
        bounded = np.isin(layout.free, model.nonlinear_index)
        # The polish refines by the logarithm what the swarm searched by it (bounded ones only:
        # a linear coefficient's box is no constraint, so its sign must stay free).
        log = bounded & np.isin(layout.free, log_searched)
        polished = polish_mod.polish(evaluator, theta_free, lo[layout.free], hi[layout.free],
                                     bounded=bounded, log=log)
        pso_cost, cost = polished.cost_before_rms_N, polished.cost_rms_N
        theta_free = polished.theta_free
    else:
        pso_cost = cost = evaluator.cost_full(theta_free)
    orc = oracle.least_squares_optimum(objective) if isinstance(objective, LinearObjective) else None
    return Solved(model, layout, sim, objective, evaluator, layout.full(theta_free), theta_free,
                   cost, pso_cost, swarm, lo, hi, polished, orc, search, log_searched)


def speed_groups(runs: Sequence[Run]) -> list[tuple[str, float | None, list[Run]]]:
    groups: dict[Any, list[Run]] = {}
    for r in runs:
        key = round(r.speed_kmh, 6) if r.speed_kmh is not None else ("run", r.name)
        groups.setdefault(key, []).append(r)
    out = []
    for key, members in groups.items():
        speed = None if isinstance(key, tuple) else float(key)
        out.append(("+".join(m.name for m in members), speed, members))
    return sorted(out, key=lambda g: (g[1] is None, g[1] or 0.0, g[0]))


def pso_info(s: Solved, options: SolveOptions) -> PSOInfo:
    sw = s.swarm
    return PSOInfo(
        particles=options.particles,
        iterations_run=int(sum(sw.iterations)),
        restarts=options.restarts,
        seed=options.seed,
        best_costs=[float(c) for c in sw.restart_costs],
        history=[[float(c) for c in h] for h in sw.history],
        iterations_per_restart=list(sw.iterations),
        stop_reasons=list(sw.stop_reasons),
        restart_seeds=list(sw.seeds),
        best_restart=sw.best_restart,
        spread_cost_rms_N=sw.spread,
        n_dims=int(sw.x.size),
        mode=s.objective.mode,
        log_scaled=[s.model.param_names[i] for i in s.log_searched],
        options=dict(sw.options),
        elapsed_s=sw.elapsed_s,
        objective_s=sw.objective_s,
    )


def bound_warnings(s: Solved) -> list[str]:
    out = []
    names = s.model.param_names
    free = s.layout.free
    for j, i in enumerate(free):
        v = s.theta_free[j]
        if v < s.lower[i] or v > s.upper[i]:
            out.append(
                f"{names[i]} = {v:.6g} lies outside the search bounds [{s.lower[i]:.4g}, "
                f"{s.upper[i]:.4g}] (the polish went there); widen them with bounds if the swarm "
                "should search that far"
            )
    search = s.search
    log = set(s.log_searched.tolist())
    for j, i in enumerate(search):
        x, lo, hi = s.swarm.x[j], s.lower[i], s.upper[i]
        # Near a bound in the coordinates the swarm moved in.
        a, b, c = (np.log([x, lo, hi]) if i in log else (x, lo, hi))
        if min(a - b, c - a) < 1e-3 * (c - b):
            nonlinear = i in set(s.model.nonlinear_index.tolist())
            out.append(
                f"the swarm's best {names[i]} = {x:.6g} is at its search bound [{lo:.4g}, {hi:.4g}]"
                + ("; the data may want a value beyond the model's range" if nonlinear
                   else "; the optimum may lie beyond it")
            )
    return out
