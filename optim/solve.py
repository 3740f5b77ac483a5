"""One fit of one model to one set of runs: bounds, objective, search space, swarm, polish, oracle.

:func:`solve` is the step every fit of :func:`optim.fit.fit_runs` shares (a load case's primary
fit, a compared model, a cross-validation fold); what it returns, :class:`Solved`, is the raw
material of the report. Warnings about a solve that need only the solve itself are here too.
What a solve guarantees (nested models, bounds that follow the data, user bounds that bind,
the certificate grid) is described in ``docs/fitting.md``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from model.hitch import HitchModel
from model.run import Run
from optim import certify, oracle, pso
from optim import polish as polish_mod
from optim import statistics as stats_mod
from optim.budget import Slot, UnbudgetedSlot
from optim.objective import (
    LinearObjective,
    ParameterLayout,
    SeparableObjective,
    SimulatorObjective,
    build_simulator,
    make_objective,
)
from optim.result import FitInputError, PSOInfo
from optim.timings import Stopwatch

__all__ = ["NestedPoint", "SolveOptions", "Solved", "bound_warnings", "nested_summary", "pso_info",
           "solve", "speed_groups", "swarm_needed"]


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


@dataclass(frozen=True)
class NestedPoint:
    """The optimum of a model the fitted one contains, as a point of the fitted model.

    Attributes
    ----------
    model, where
        The nested model's name and where it sits in the fitted one (``"no lag: tau = 0"``).
    theta
        The point in the fitted model's parameters (all, model order), ``None`` when it is not
        in the fit's space (a fixed value or a user's bound excludes it): see ``excluded``.
    nested_parameters
        The nested model's own optimum, by name.
    cost_rms_N
        The objective there (N), recomputed by the fitted model's evaluator.
    excluded
        Why the point is not in the fit's space (``None`` when it is).
    """

    model: str
    where: str
    theta: np.ndarray | None
    nested_parameters: dict[str, float]
    cost_rms_N: float | None
    excluded: str | None = None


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
    swarm: pso.SwarmResult | None
    """``None`` when the solve ran no swarm (``use_swarm=False``)."""
    lower: np.ndarray
    upper: np.ndarray
    polish: polish_mod.PolishOutcome | None
    oracle: oracle.OracleResult | None
    search: np.ndarray
    log_searched: np.ndarray
    nested: list[NestedPoint] = field(default_factory=list)
    fell_back_to: str | None = None
    """The nested model whose optimum the fit ended at because the search and polish ended
    above it (``None``: they did not)."""
    user_bounds: tuple[str, ...] = ()
    """Names of the parameters the user bounded (the bounds bind the swarm and polish alike)."""
    grid: tuple | None = None
    """The certificate's grid over the free nonlinear parameters (:func:`optim.certify.grid_scan`)."""
    from_grid: bool = False
    """Whether the fit was refined from the grid's best point (the search had missed it)."""
    fast_path_cost_error: float | None = None
    """Relative difference of the swarm's best cost (fast normal equations of a lag) from the
    exact cost there (``None``: the swarm's costs were exact)."""
    statistics: stats_mod.LinearStatistics | None = None
    """The runs' statistics when the model is linear (then ``sim`` is ``None``: nothing of the
    solve touched the samples)."""

    @property
    def n_samples(self) -> int:
        """Windowed samples of the runs."""
        return self.statistics.n_samples if self.sim is None else self.sim.n_windowed


def _nested_points(model: HitchModel, runs: Sequence[Run], options: SolveOptions,
                   layout: ParameterLayout, evaluator, lo: np.ndarray, hi: np.ndarray,
                   user_bounded: np.ndarray,
                   cache: stats_mod.StatisticsCache) -> list[NestedPoint]:
    """The optimum of each model ``model`` nests (:meth:`~model.hitch.HitchModel.nests`) on the
    same runs, embedded in ``model``'s parameters and costed by ``evaluator``.

    A nested model is fitted with the fixed values and bounds of the names it shares; linear
    ones exactly (the least-squares oracle), others by :func:`solve` itself (so a chain of
    nestings is followed). The embedded point must respect the fit's fixed values, the
    nonlinear parameters' bounds and the user's bounds, or it is reported as excluded.
    """
    out = []
    names = model.param_names
    for nesting in model.nests():
        nm = nesting.model
        shared_fixed = {k: v for k, v in options.fixed.items() if k in nm.param_names}
        shared_bounds = {k: v for k, v in options.bounds.items() if k in nm.param_names}
        nopt = _Restricted(options, fixed=shared_fixed, bounds=shared_bounds)
        nlayout = ParameterLayout.build(nm, shared_fixed)
        if not nlayout.free.size:
            continue
        if stats_mod.supports(nm):
            nstats = cache.combined(nm, runs, options.window_s, options.weights)
            nobj = LinearObjective(nm, None, nlayout, statistics=nstats)
        else:
            nsim = build_simulator(nm, runs, window_s=options.window_s, weights=options.weights)
            nobj = make_objective(nm, nsim, nlayout, options.method)
        if isinstance(nobj, LinearObjective):
            nlo, nhi = (_bounds_of_statistics(nm, nobj.statistics, shared_bounds)
                        if nobj.sim is None else _bounds(nm, runs, shared_bounds))
            bounded = _user_mask(nm, shared_bounds)
            orc = oracle.least_squares_optimum(
                nobj, lower=np.where(bounded, nlo, -np.inf)[nlayout.free],
                upper=np.where(bounded, nhi, np.inf)[nlayout.free])
            theta_n = orc.theta
        else:
            theta_n = solve(nm, runs, nopt, UnbudgetedSlot(), polish=True, cache=cache).theta
        theta = nesting.embed(theta_n[None, :])[0]
        params = {n: float(v) for n, v in zip(nm.param_names, theta_n, strict=True)}
        why = None
        fixed_pos = [i for i in range(len(names)) if i not in set(layout.free.tolist())]
        for i in fixed_pos:
            if theta[i] != layout.fixed_values[i]:
                why = (f"{names[i]} is fixed at {layout.fixed_values[i]:.6g}, the {nm.name} "
                       f"optimum has {theta[i]:.6g} there")
                break
        if why is None:
            limit = user_bounded | np.isin(np.arange(len(names)), model.nonlinear_index)
            for i in layout.free:
                if limit[i] and not (lo[i] <= theta[i] <= hi[i]):
                    why = (f"the {nm.name} optimum has {names[i]} = {theta[i]:.6g}, outside "
                           f"the bounds [{lo[i]:.4g}, {hi[i]:.4g}]")
                    break
        if why is not None:
            out.append(NestedPoint(nm.name, nesting.where, None, params, None, why))
            continue
        cost = evaluator.cost_full(theta[layout.free])
        out.append(NestedPoint(nm.name, nesting.where, theta, params, float(cost)))
    return out


class _Restricted:
    """``options`` with other fixed values and bounds (for a nested model's solve)."""

    def __init__(self, options: SolveOptions, **changes: Any):
        self._options = options
        self._changes = changes

    def __getattr__(self, name: str) -> Any:
        if name in self._changes:
            return self._changes[name]
        return getattr(self._options, name)


def _user_mask(model: HitchModel, overrides: Mapping[str, tuple[float, float]]) -> np.ndarray:
    """Boolean per parameter (model order): bounded by the user."""
    return np.array([n in overrides for n in model.param_names], dtype=bool)


def _bounds(model: HitchModel, runs: Sequence[Run], overrides: Mapping[str, tuple[float, float]]):
    return _with_overrides(model, *model.default_bounds(runs), overrides)


def _bounds_of_statistics(model: HitchModel, stats: stats_mod.LinearStatistics,
                          overrides: Mapping[str, tuple[float, float]]):
    """:meth:`~model.hitch.HitchModel.default_bounds` of a linear model from its runs' whole-run
    sums of squares (the scale rule ``10 rms(F_xh) / rms(x_j)``), without the samples."""
    sq = np.sum([r.whole_sq for r in stats.runs], axis=0)
    n = float(sum(r.whole_n for r in stats.runs))
    y_rms = float(np.sqrt(sq[-1] / n)) or 1.0
    x_rms = np.sqrt(sq[:-1] / n)
    half = np.where(x_rms > 0, 10.0 * y_rms / np.where(x_rms > 0, x_rms, 1.0), 10.0 * y_rms)
    lo, hi = np.empty(model.n_params), np.empty(model.n_params)
    lo[model.linear_index], hi[model.linear_index] = -half, half
    return _with_overrides(model, lo, hi, overrides)


def _with_overrides(model: HitchModel, lo, hi, overrides: Mapping[str, tuple[float, float]]):
    lo, hi = np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)
    for k, (a, b) in overrides.items():
        i = model.param_names.index(k)
        lo[i], hi[i] = float(a), float(b)
    # A regressor that is zero throughout gives a zero-width box; any value explains it equally.
    zero = ~(hi > lo)
    lo[zero], hi[zero] = lo[zero] - 1.0, hi[zero] + 1.0
    return lo, hi


BOX_MARGIN = 2.0
"""A linear coefficient's default search box reaches this multiple of its least-squares value
(plus :data:`BOX_SIGMAS` standard errors) on either side of it."""

BOX_SIGMAS = 10.0
"""Standard errors of the least-squares value added to a linear coefficient's default box."""


def _oracle_std_errors(objective: LinearObjective, orc: oracle.OracleResult) -> np.ndarray:
    """Plain standard errors ``sqrt(s^2 diag((A'A)^-1))`` of the least-squares coefficients (NaN
    where the design is singular); only the search box's width depends on them."""
    # A zero column (a regressor absent from these runs) makes the correlation 0/0; only the
    # errors are wanted here.
    with np.errstate(invalid="ignore", divide="ignore"):
        unc = polish_mod.uncertainty(objective, orc.theta_free,
                                     objective.polish_jacobian(orc.theta_free))
    return np.where(np.isfinite(unc.std_errors), unc.std_errors, 0.0)


def _follow_data(model: HitchModel, layout: ParameterLayout, lo: np.ndarray, hi: np.ndarray,
                 user_bounded: np.ndarray, centre: np.ndarray, se: np.ndarray):
    """Default boxes of the free linear coefficients that follow the data: centred on the
    least-squares value ``c`` (the oracle, or the nested model's optimum for a nonlinear model),
    ``c +- (BOX_MARGIN |c| + BOX_SIGMAS se)``.

    The scale rule of :meth:`~model.hitch.HitchModel.default_bounds` does not know where the
    optimum is: with a quasi-static F_zh the optimum's B24 and O_ff can lie far outside it (24
    against +-3.6), and a swarm cannot find what its box excludes; when the optimum is inside,
    the scale box is mostly far wider than needed. The box here always contains the optimum
    with a margin and both signs (``c - 2|c| <= -|c|``), so it still does not presume a sign.
    User bounds are left as given; a coefficient with ``c = 0`` and no error keeps its scale box.
    """
    lo, hi = lo.copy(), hi.copy()
    free = set(layout.free.tolist())
    for i in model.linear_index:
        if i not in free or user_bounded[i] or not np.isfinite(centre[i]):
            continue
        half = BOX_MARGIN * abs(centre[i]) + BOX_SIGMAS * (se[i] if np.isfinite(se[i]) else 0.0)
        if half > 0:
            lo[i], hi[i] = centre[i] - half, centre[i] + half
    return lo, hi


def _search_space(objective, lo: np.ndarray, hi: np.ndarray, search: np.ndarray, kind: str,
                  user_bounded: np.ndarray):
    """The swarm's coordinates. Box-scaled dimensions with positive bounds more than a decade
    apart are searched by their logarithm (:func:`optim.pso.log_scaled`); whitened ones never.
    A coefficient the user bounded is never whitened: a rotated box reaches outside its native
    bounds, and the user's bounds bind the swarm."""
    lo_s, hi_s = lo[search], hi[search]
    if kind == "box" or isinstance(objective, SeparableObjective):
        return pso.box_space(lo_s, hi_s)
    boxed = user_bounded[search]
    if isinstance(objective, LinearObjective):
        pos = np.flatnonzero(~boxed)
        G = objective.gram[np.ix_(pos, pos)]
        if not pos.size:
            return pso.box_space(lo_s, hi_s)
        return pso.whitened_space(lo_s, hi_s, G, pos,
                                  coupling=objective.gram[pos] if boxed.any() else None)
    # Full search of a nonlinear model: whiten the linear block by its normal matrix at the
    # middle of the nonlinear bounds (the geometric middle of log-searched ones); the nonlinear
    # parameters stay box-scaled.
    nl = objective.model.nonlinear_index
    log_nl = pso.log_scaled(lo[nl], hi[nl])
    with np.errstate(divide="ignore", invalid="ignore"):
        middle = np.where(log_nl, np.sqrt(np.abs(lo[nl] * hi[nl])), 0.5 * (lo[nl] + hi[nl]))
    mid_nl = np.where(np.isin(nl, search), middle, objective.layout.fixed_values[nl])
    pos, G = objective.linear_gram(mid_nl)
    keep = ~boxed[pos]
    pos, G = pos[keep], G[np.ix_(keep, keep)]
    return pso.whitened_space(lo_s, hi_s, G, pos) if pos.size else pso.box_space(lo_s, hi_s)


def solve(
    model: HitchModel,
    runs: Sequence[Run],
    options: SolveOptions,
    slot: Slot,
    *,
    polish: bool,
    cache: stats_mod.StatisticsCache | None = None,
    clock: Stopwatch | None = None,
    use_swarm: bool = True,
) -> Solved:
    """Fit ``model`` to ``runs`` (see the module docstring).

    A linear model is solved from its runs' statistics (:mod:`optim.statistics`), taken from
    ``cache`` (computed there when missing: a fold or a compared model of a job shares them);
    other models through their simulator. ``clock`` times the stages (:mod:`optim.timings`).
    Without ``use_swarm`` (a linear model with ``polish`` only: :func:`swarm_needed`), the
    polish starts from the least-squares optimum instead of a swarm's best, and ``slot`` is not
    used (``Solved.swarm`` is ``None``).
    """
    if not use_swarm and swarm_needed(model, polish):
        raise ValueError(f"model {model.name!r} needs its swarm (nonlinear, or no polish)")
    clock = clock or Stopwatch()
    cache = cache if cache is not None else stats_mod.StatisticsCache(clock)
    layout = ParameterLayout.build(model, options.fixed)
    user_bounded = _user_mask(model, options.bounds)
    sim = stats = None
    try:
        with clock.stage("statistics"):
            if stats_mod.supports(model):
                stats = cache.combined(model, runs, options.window_s, options.weights)
            else:
                sim = build_simulator(model, runs, window_s=options.window_s,
                                      weights=options.weights)
    except ValueError as exc:
        raise FitInputError(str(exc)) from None
    if stats is not None:
        lo, hi = _bounds_of_statistics(model, stats, options.bounds)
        objective = LinearObjective(model, None, layout, statistics=stats)
    else:
        lo, hi = _bounds(model, runs, options.bounds)
        objective = make_objective(model, sim, layout, options.method)
    if isinstance(objective, SeparableObjective):
        search = objective.search_index
        evaluator = SimulatorObjective(model, sim, layout)
    else:
        search = layout.free
        evaluator = objective
    with clock.stage("polish"):
        return _search(model, runs, options, slot, polish, cache, clock, sim, stats, layout,
                       user_bounded, lo, hi, objective, search, evaluator, use_swarm)


def swarm_needed(model: HitchModel, polish: bool) -> bool:
    """Whether a fit whose swarm is not reported (a cross-validation fold) needs one.

    A linear model's polish is Gauss-Newton on a quadratic, exact from any start: from the
    least-squares optimum it ends where it would from any swarm's best, so such a fold needs
    no swarm (``docs/fitting.md``, "Sufficient statistics of linear models")."""
    return not (stats_mod.supports(model) and polish)


def _search(model, runs, options, slot, polish, cache, clock, sim, stats, layout, user_bounded,
            lo, hi, objective, search, evaluator, use_swarm=True) -> Solved:
    """The rest of :func:`solve`: nested points, oracle, swarm, polish, certificate grid (timed
    as ``polish`` but for the swarm)."""
    nested = _nested_points(model, runs, options, layout, evaluator, lo, hi, user_bounded, cache)
    inside = [p for p in nested if p.theta is not None]
    orc = None
    if isinstance(objective, LinearObjective):
        orc = oracle.least_squares_optimum(
            objective, lower=np.where(user_bounded, lo, -np.inf)[layout.free],
            upper=np.where(user_bounded, hi, np.inf)[layout.free])
        se = np.zeros(model.n_params)
        se[layout.free] = _oracle_std_errors(objective, orc)
        lo, hi = _follow_data(model, layout, lo, hi, user_bounded, orc.theta, se)
    elif inside:
        best = min(inside, key=lambda p: p.cost_rms_N)
        lo, hi = _follow_data(model, layout, lo, hi, user_bounded, best.theta,
                              np.zeros(model.n_params))
    fast_error = None
    if use_swarm:
        space = _search_space(objective, lo, hi, search, options.search_space, user_bounded)
        with clock.stage("swarms"):
            swarm = pso.minimize(
                objective, lo[search], hi[search], space=space,
                particles=options.particles, iterations=options.iterations,
                restarts=options.restarts, seed=options.seed, ftol=options.ftol,
                stall_iterations=options.stall_iterations, time_budget_s=slot.begin(),
                callback=slot.on_iteration,
                seed_points=np.array([p.theta[search] for p in inside]) if inside else None,
            )
        slot.finish(swarm)
        if isinstance(objective, SeparableObjective):
            theta_free = objective.assemble(swarm.x[None, :])[0]
            if sim.fast_normal_equations:
                # The swarm's costs came from the lag's fast normal equations: check its best
                # against the exact evaluation (the costs reported are the evaluator's, exact).
                exact = evaluator.cost_full(theta_free)
                fast_error = float(abs(swarm.cost - exact) / exact) if exact > 0 else 0.0
        else:
            theta_free = swarm.x
        log_searched = search[space.log_mask]
    else:
        swarm, theta_free, log_searched = None, orc.theta_free, np.zeros(0, dtype=int)
    bounded = np.isin(layout.free, model.nonlinear_index) | user_bounded[layout.free]
    # The polish refines by the logarithm what the swarm searched by it (bounded ones only:
    # a default linear box is a search aid, not a constraint, so its sign must stay free).
    log = bounded & np.isin(layout.free, log_searched)

    profile = _profile(model, sim, layout, objective, user_bounded)

    def refine(start: np.ndarray) -> polish_mod.PolishOutcome:
        if profile is not None:
            return polish_mod.profiled_polish(profile, evaluator, start, lo[layout.free],
                                              hi[layout.free], log=log)
        return polish_mod.polish(evaluator, start, lo[layout.free], hi[layout.free],
                                 bounded=bounded, log=log)

    polished = None
    if polish:
        polished = refine(theta_free)
        pso_cost, cost = polished.cost_before_rms_N, polished.cost_rms_N
        theta_free = polished.theta_free
    else:
        pso_cost = cost = evaluator.cost_full(theta_free)
    # The nested optimum is a point of this model: the fit never ends above it. The seeded
    # swarm normally sees to that; the separable search's per-particle solve (a pseudo-inverse)
    # can end a rounding above the nested model's exact oracle, or a polish can fail.
    fell_back = None
    best_nested = min(inside, key=lambda p: p.cost_rms_N, default=None)
    if best_nested is not None and best_nested.cost_rms_N < cost:
        start = best_nested.theta[layout.free]
        fell_back = best_nested.model
        if polish:
            polished = refine(start)
            cost, theta_free = polished.cost_rms_N, polished.theta_free
        else:
            cost, theta_free = best_nested.cost_rms_N, start
    # The certificate's grid (one or two free nonlinear parameters): a region the swarm missed
    # is not left unused; the fit is refined from the grid's best point when that is lower.
    grid = certify.grid_scan(model, sim, layout, lo, hi)
    from_grid = False
    if grid is not None:
        points, grid_costs = grid[0], grid[1]
        j = int(np.argmin(grid_costs))
        if grid_costs[j] < cost * (1.0 - certify.BEATEN_NOTE_FRACTION):
            sep = (objective if isinstance(objective, SeparableObjective)
                   else SeparableObjective(model, sim, layout))
            start = sep.assemble(points[j][None, :])[0]
            if polish:
                candidate = refine(start)
                if candidate.cost_rms_N < cost:
                    polished, from_grid = candidate, True
                    cost, theta_free = candidate.cost_rms_N, candidate.theta_free
            else:
                c = evaluator.cost_full(start)
                if c < cost:
                    cost, theta_free, from_grid = c, start, True
    return Solved(model, layout, sim, objective, evaluator, layout.full(theta_free), theta_free,
                  cost, pso_cost, swarm, lo, hi, polished, orc, search, log_searched, nested,
                  fell_back, tuple(options.bounds), grid, from_grid, fast_error, stats)


def _profile(model: HitchModel, sim, layout: ParameterLayout, objective,
             user_bounded: np.ndarray) -> SeparableObjective | None:
    """The separable objective the polish profiles over (variable projection,
    :func:`optim.polish.profiled_polish`), or ``None`` for the polish on the full residual.

    Variable projection needs the profiled cost to be cheap and exact: the simulator's fast
    normal equations (a lagged model's). A free linear coefficient the user bounded keeps the
    full polish (the profile's per-point least squares knows no bounds)."""
    if sim is None or not sim.fast_normal_equations:
        return None
    free = set(layout.free.tolist())
    if not any(i in free for i in model.nonlinear_index.tolist()):
        return None
    if any(user_bounded[i] for i in model.linear_index.tolist() if i in free):
        return None
    if isinstance(objective, SeparableObjective):
        return objective
    return SeparableObjective(model, sim, layout)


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
        fast_path_cost_error=s.fast_path_cost_error,
    )


def nested_summary(s: Solved) -> list[dict[str, Any]]:
    """The report's view of :attr:`Solved.nested` (see ``LoadCaseFit.nested``)."""
    out = []
    for p in s.nested:
        out.append({
            "model": p.model, "where": p.where, "cost_rms_N": p.cost_rms_N,
            "parameters": dict(p.nested_parameters),
            "cost_below_N": None if p.cost_rms_N is None else float(p.cost_rms_N - s.cost_rms_N),
            "excluded": p.excluded,
        })
    return out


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
            user = names[i] in s.user_bounds
            out.append(
                f"the swarm's best {names[i]} = {x:.6g} is at its search bound [{lo:.4g}, {hi:.4g}]"
                + ("; your bound binds: the fit is the optimum within it, the data want a value "
                   "beyond it" if user else
                   "; the data may want a value beyond the model's range" if nonlinear
                   else "; the optimum may lie beyond it")
            )
    return out
