"""Fit hitch models to runs: one fit per load case, with oracle, polish, validation, comparison.

For each load case (the runs of one payload, all speeds together):

1. the swarm (:func:`optim.pso.minimize`) searches the free parameters inside data-derived,
   sign-free bounds (``model.default_bounds``, with the caller's overrides), on the exact
   sufficient-statistics cost for linear models, or on the simulator / separable cost for
   nonlinear ones (:mod:`optim.objective`);
2. :func:`optim.polish.polish` refines the best point by local least squares and gives standard
   errors, correlations, the condition number and identifiability warnings;
3. for models linear in their free coefficients the least-squares optimum
   (:mod:`optim.oracle`) is reported beside it, with the gap;
4. per-run scores (:mod:`optim.metrics`), leave-one-speed-out cross-validation, and the same
   procedure for each ``compare`` model on the same runs.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from typing import Any

import numpy as np

from model.hitch import HitchModel
from model.run import Run
from optim import metrics, oracle, pso
from optim import polish as polish_mod
from optim.objective import (
    LinearObjective,
    ParameterLayout,
    SeparableObjective,
    SimulatorObjective,
    build_simulator,
    make_objective,
)
from optim.options import (
    FitOptions,
    RunMeta,
    _plain,
    check,
    compare_model,
    group_by_payload,
)
from optim.result import (
    CrossValidationFold,
    FitCancelled,
    FitInputError,
    FitProgress,
    FitReport,
    LoadCaseFit,
    ModelComparison,
    PolishInfo,
    PSOInfo,
)

__all__ = [
    "FitCancelled",
    "FitInputError",
    "FitOptions",
    "FitProgress",
    "FitReport",
    "fit_load_case",
    "fit_runs",
    "group_by_payload",
]

ProgressCallback = Callable[[FitProgress], "bool | None"]

ORACLE_GAP_WARN_PCT = 0.1
"""A swarm further than this above the least-squares optimum gets a warning."""

ORACLE_BELOW_NOTE_PCT = 1e-6
"""A fitted cost further below the least-squares optimum than this (a nearly collinear design's
rounding) gets a warning explaining it."""

PRIMARY_BUDGET_WEIGHT = 2.0
"""Share of the time budget of a load case's primary fit (the one reported) against a compared
model's or a cross-validation fold's (1)."""

RESTART_SPREAD_WARN = 0.01
"""Restarts whose best costs differ by more than this fraction disagree (warning)."""


# -- progress and the time budget ----------------------------------------------------------


@dataclass
class _Slot:
    """One swarm's share of the job: its progress callback, its time budget, and its record."""

    job: _Job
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


class _Job:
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

    def __init__(self, callback: ProgressCallback | None, total_swarms: int, options: FitOptions,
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

    def swarm(self, *, stage: str, load_case: int, payload_kg: float | None, model: str) -> _Slot:
        """A slot for the next swarm (``_solve`` calls its ``begin``, ``on_iteration``, ``finish``)."""
        return _Slot(self, stage, load_case, payload_kg, model, self.done)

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


# -- one fit --------------------------------------------------------------------------------


@dataclass
class _Solved:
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


def _solve(
    model: HitchModel,
    runs: Sequence[Run],
    options: FitOptions,
    slot: _Slot,
    *,
    polish: bool,
) -> _Solved:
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
    return _Solved(model, layout, sim, objective, evaluator, layout.full(theta_free), theta_free,
                   cost, pso_cost, swarm, lo, hi, polished, orc, search, log_searched)


def _speed_groups(runs: Sequence[Run]) -> list[tuple[str, float | None, list[Run]]]:
    groups: dict[Any, list[Run]] = {}
    for r in runs:
        key = round(r.speed_kmh, 6) if r.speed_kmh is not None else ("run", r.name)
        groups.setdefault(key, []).append(r)
    out = []
    for key, members in groups.items():
        speed = None if isinstance(key, tuple) else float(key)
        out.append(("+".join(m.name for m in members), speed, members))
    return sorted(out, key=lambda g: (g[1] is None, g[1] or 0.0, g[0]))


def _pso_info(s: _Solved, options: FitOptions) -> PSOInfo:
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


def _bound_warnings(s: _Solved) -> list[str]:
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


LAG_DELAY = "lag_delay_s"
"""Name of the lag's effective delay ``2 zeta / wn`` among a fit's derived quantities."""


def _lag_delay(free_names: Sequence[str], theta_free: np.ndarray, unc: polish_mod.Uncertainty,
               ) -> tuple[dict[str, dict[str, Any]], dict[tuple[str, str], str]]:
    """The lag's effective delay when ``wn`` and ``zeta`` are not separately identified.

    ``2 zeta / wn`` is the first moment (mean delay) of the lag's impulse response:
    ``wn^2 / (s^2 + 2 zeta wn s + wn^2) = 1 - (2 zeta / wn) s + O(s^2)``. A lag fast against
    the inputs (or heavily damped, nearly first order with that time constant) acts on them
    through this term alone, so the data fix the delay and leave ``wn`` and ``zeta`` free to
    trade along it (|correlation| near 1). The delay's standard error is the delta method's
    ``g' C g`` with ``g = (-2 zeta / wn^2, 2 / wn)``; ``g`` is orthogonal to the trade-off
    direction ``(wn, zeta)``, so it stays finite when the two errors are huge.

    Returns
    -------
    derived
        ``{"lag_delay_s": {value, std_error, unit, description}}`` or ``{}``.
    notes
        ``{("wn", "zeta"): warning}`` replacing the generic correlation warning of the pair.
    """
    if "wn" not in free_names or "zeta" not in free_names:
        return {}, {}
    i, j = free_names.index("wn"), free_names.index("zeta")
    c = unc.correlation[i, j]
    if not (np.isfinite(c) and abs(c) > polish_mod.CORRELATION_WARN):
        return {}, {}
    wn, zeta = float(theta_free[i]), float(theta_free[j])
    value = 2.0 * zeta / wn
    g = np.array([-2.0 * zeta / wn**2, 2.0 / wn])
    cov = unc.covariance[np.ix_([i, j], [i, j])]
    if not np.all(np.isfinite(cov)):
        cov = unc.pseudo_covariance[np.ix_([i, j], [i, j])]
    var = float(g @ cov @ g)
    se = float(np.sqrt(var)) if np.isfinite(var) and var >= 0 else None
    derived = {LAG_DELAY: {
        "value": value,
        "std_error": se,
        "unit": "s",
        "description": "effective delay 2 zeta / wn of the response lag (identified even when "
                       "wn and zeta separately are not)",
    }}
    pm = f" ± {se * 1e3:.3g}" if se is not None else ""
    note = (
        f"wn and zeta are {'' if c > 0 else 'anti-'}correlated ({c:+.4f}): on these runs the lag "
        "acts only through its mean delay (it is fast against the inputs, or heavily damped), so "
        "the data do not determine its natural frequency and damping ratio separately (their "
        "values and standard errors are not meaningful), but they do determine its effective "
        f"delay 2 zeta / wn = {value * 1e3:.4g}{pm} ms ({LAG_DELAY})"
    )
    return derived, {("wn", "zeta"): note}


def fit_load_case(
    model: HitchModel,
    runs: Sequence[Run],
    options: FitOptions = FitOptions(),  # noqa: B008 - frozen, so a shared default is safe
    *,
    payload_kg: float | None = None,
    load_case: int = 0,
    progress: _Job | None = None,
) -> tuple[LoadCaseFit, _Solved]:
    """Fit ``model`` to the runs of one load case (see the module docstring for the steps)."""
    t0 = time.perf_counter()
    if progress is None:
        n_speeds = len(_speed_groups(runs))
        n_folds = n_speeds if options.cross_validate and n_speeds >= 2 else 0
        progress = _Job(None, 1 + n_folds, options, 1, t0,
                        total_weight=PRIMARY_BUDGET_WEIGHT + n_folds)
    slot = progress.swarm(stage="fit", load_case=load_case, payload_kg=payload_kg, model=model.name)
    s = _solve(model, runs, options, slot, polish=options.polish)
    names = model.param_names
    free_names = s.layout.free_names
    warnings: list[str] = []
    std = {n: None for n in names}
    corr: dict[str, dict[str, float]] = {}
    derived: dict[str, dict[str, Any]] = {}
    polish_info = None
    cond = None
    if s.polish is not None:
        unc = polish_mod.uncertainty(s.evaluator, s.theta_free, s.polish.jacobian)
        for j, n in enumerate(free_names):
            std[n] = float(unc.std_errors[j]) if np.isfinite(unc.std_errors[j]) else None
        corr = {a: {b: float(unc.correlation[i, j]) for j, b in enumerate(free_names)}
                for i, a in enumerate(free_names)}
        cond = unc.condition_number
        derived, notes = _lag_delay(free_names, s.theta_free, unc)
        warnings += polish_mod.identifiability_warnings(free_names, unc, pair_notes=notes)
        polish_info = PolishInfo(
            success=s.polish.success, message=s.polish.message, nfev=s.polish.nfev,
            cost_before_rms_N=s.polish.cost_before_rms_N, cost_after_rms_N=s.polish.cost_rms_N,
            accepted=s.polish.accepted, condition_number=cond,
            residual_lag1_autocorrelation=unc.lag1_autocorrelation,
            std_error_inflation=unc.inflation, dof=unc.dof,
        )
    warnings += _bound_warnings(s)
    sw = s.swarm
    cut = sum(r == "time" for r in sw.stop_reasons)
    if cut:
        warnings.append(
            f"the time budget cut {cut} of {len(sw.stop_reasons)} restarts of this fit short "
            f"(after {', '.join(str(i) for i, r in zip(sw.iterations, sw.stop_reasons, strict=True) if r == 'time')} "
            f"of {options.iterations} iterations): the swarm may not have converged"
            + ("; the polish refined its best" if s.polish is not None and s.polish.accepted else "")
        )
    if len(sw.restart_costs) > 1 and sw.spread > RESTART_SPREAD_WARN * max(sw.cost, 1e-300):
        warnings.append(
            f"the {len(sw.restart_costs)} restarts disagree: best costs "
            f"{', '.join(f'{c:.6g}' for c in sw.restart_costs)} N; more particles or iterations "
            "may find a better optimum"
        )
    oracle_cost = oracle_gap = pso_gap = oracle_rounding = None
    oracle_params = None
    if s.oracle is not None:
        oracle_cost = s.oracle.cost_rms_N
        oracle_rounding = s.oracle.rounding_rms_N
        oracle_params = {n: float(v) for n, v in zip(names, s.oracle.theta, strict=True)}
        oracle_gap = oracle.oracle_gap_pct(s.cost_rms_N, oracle_cost)
        pso_gap = oracle.oracle_gap_pct(s.pso_cost_rms_N, oracle_cost)
        if oracle_gap < -ORACLE_BELOW_NOTE_PCT:
            below = oracle_cost - s.cost_rms_N
            rounding = oracle_rounding + s.objective.cost_rounding_N(s.theta_free)
            warnings.append(
                f"the fitted cost is {below:.3g} N ({-oracle_gap:.3g} %) below the least-squares "
                f"optimum's: "
                + (f"within their rounding (up to {rounding:.3g} N)" if below <= rounding else
                   f"more than their rounding ({rounding:.3g} N) explains; please report this")
                + (f"; the design is nearly collinear (condition number {s.oracle.condition_number:.3g}), "
                   "so the optimum's coefficients are huge and cancel in the residual"
                   if s.oracle.condition_number > polish_mod.CONDITION_WARN else "")
            )
        if pso_gap > ORACLE_GAP_WARN_PCT:
            warnings.append(
                f"the swarm stopped {pso_gap:.3g} % above the least-squares optimum "
                f"({s.pso_cost_rms_N:.6g} N against {oracle_cost:.6g} N)"
                + ("; the polish closed the gap" if oracle_gap <= ORACLE_GAP_WARN_PCT else "")
            )
    per_run = []
    preds = s.evaluator.predict_runs(s.theta)
    for run, pred, sl in zip(s.sim.runs, preds, s.sim.slices, strict=True):
        per_run.append(metrics.per_run_metrics(
            run.name, run.speed_kmh, pred, s.sim.y[sl],
            weight=float(options.weights.get(run.name, 1.0)),
        ))

    cv: list[CrossValidationFold] = []
    if options.cross_validate:
        groups = _speed_groups(runs)
        if len(groups) < 2:
            warnings.append("cross-validation skipped: the load case has runs of a single speed")
        else:
            for label, speed, held in groups:
                train = [r for r in runs if r not in held]
                slot = progress.swarm(stage="cross-validation", load_case=load_case,
                                      payload_kg=payload_kg, model=model.name)
                fold = _solve(model, train, options, slot, polish=options.polish)
                held_sim = build_simulator(model, held, window_s=options.window_s)
                pred = held_sim.predict_windowed(fold.theta[None, :])[0]
                ref = held_sim.y
                cv.append(CrossValidationFold(
                    held_out=label, speed_kmh=speed,
                    nrmse_pct=metrics.nrmse_pct(pred, ref), rmse_N=metrics.rmse(pred, ref),
                    rms_error_pct=metrics.rms_error_pct(pred, ref), r2=metrics.r2(pred, ref),
                    parameters={n: float(v) for n, v in zip(names, fold.theta, strict=True)},
                ))

    fit = LoadCaseFit(
        payload_kg=payload_kg,
        runs=[r.name for r in runs],
        model=model.name,
        parameters={n: float(v) for n, v in zip(names, s.theta, strict=True)},
        std_errors=std,
        correlation=corr,
        cost_rms_N=s.cost_rms_N,
        oracle_cost_rms_N=oracle_cost,
        pso=_pso_info(s, options),
        warnings=warnings,
        cross_validation=cv,
        per_run=per_run,
        model_options={k: _plain(v) for k, v in model.options().items()},
        units=dict(zip(names, model.param_units, strict=True)),
        oracle_parameters=oracle_params,
        oracle_gap_pct=oracle_gap,
        oracle_rounding_rms_N=oracle_rounding,
        derived=derived,
        pso_cost_rms_N=s.pso_cost_rms_N,
        pso_oracle_gap_pct=pso_gap,
        polish=polish_info,
        condition_number=cond,
        bounds={n: [float(s.lower[i]), float(s.upper[i])] for i, n in enumerate(names)
                if i in set(s.layout.free.tolist())},
        fixed={k: float(v) for k, v in options.fixed.items()},
        n_samples=s.sim.n_windowed,
        elapsed_s=time.perf_counter() - t0,
    )
    return fit, s


def _versions() -> tuple[str, dict[str, str]]:
    def v(pkg: str) -> str:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return "unknown"

    own = v("hitchfit")
    return own, {"hitchfit": own, "numpy": np.__version__, "scipy": v("scipy"), "pyswarms": v("pyswarms")}


def fit_runs(
    runs: Sequence[Run],
    options: FitOptions = FitOptions(),  # noqa: B008 - frozen, so a shared default is safe
    *,
    callback: ProgressCallback | None = None,
) -> FitReport:
    """Fit ``options.model`` to ``runs``, one fit per load case (payload).

    Parameters
    ----------
    runs
        The runs; each needs ``payload_kg`` unless ``options.single_group``.
    options
        :class:`FitOptions`.
    callback
        Called with a :class:`FitProgress` after every PSO iteration; returning ``True`` cancels.
        Called once more when the job is complete, with ``stage="done"`` and ``fraction`` exactly
        1 (its return value is then ignored).

    Returns
    -------
    FitReport

    Raises
    ------
    FitInputError
        No runs, a run without payload, an unknown model or parameter name, bad bounds, weights
        or window.
    FitCancelled
        When the callback returned ``True`` (within one PSO iteration).
    model.errors.RunFormatError
        A run lacks a channel the model needs (the message names it).
    """
    t0 = time.perf_counter()
    runs = list(runs)
    # Channels are checked below as the runs are read (naming the file's channel), not here.
    model = check(options, [RunMeta.of_run(r, with_roles=False) for r in runs])
    groups = group_by_payload(runs, single_group=options.single_group)
    compared: list[tuple[HitchModel, FitOptions]] = []
    report_warnings: list[str] = []
    for name in dict.fromkeys(options.compare):
        if name == options.model:
            continue
        cm, note = compare_model(name, options.model_options)
        if note:
            report_warnings.append(note)
        # Bounds and fixed values name the primary's parameters; keep those the compared model shares.
        copt = FitOptions(**{
            **{f: getattr(options, f) for f in options.__dataclass_fields__},
            "bounds": {k: v for k, v in options.bounds.items() if k in cm.param_names},
            "fixed": {k: v for k, v in options.fixed.items() if k in cm.param_names},
            "cross_validate": False,
        })
        compared.append((cm, copt))
    for run in runs:
        run.require("hitch_fx", *model.required_roles())
        for cm, _ in compared:
            run.require(*cm.required_roles())
        for w in run.metadata.get("warnings", []) or []:
            report_warnings.append(f"{run.name}: {w}")

    n_swarms = 0
    weight = 0.0
    for _, members in groups:
        n_speeds = len(_speed_groups(members))
        n_folds = n_speeds if options.cross_validate and n_speeds >= 2 else 0
        n_swarms += 1 + len(compared) + n_folds
        weight += PRIMARY_BUDGET_WEIGHT + len(compared) + n_folds
    progress = _Job(callback, n_swarms, options, len(groups), t0, total_weight=weight)

    load_cases: list[LoadCaseFit] = []
    comparison: list[ModelComparison] = []
    for index, (payload, members) in enumerate(groups):
        fit, _ = fit_load_case(model, members, options, payload_kg=payload, load_case=index,
                               progress=progress)
        load_cases.append(fit)
        costs = {model.name: fit.cost_rms_N}
        params: dict[str, dict[str, float]] = {}
        nrmse = {model.name: {p.name: p.nrmse_pct for p in fit.per_run}}
        thesis = {model.name: {p.name: p.rms_error_pct for p in fit.per_run}}
        for cm, copt in compared:
            slot = progress.swarm(stage="compare", load_case=index, payload_kg=payload,
                                  model=cm.name)
            s = _solve(cm, members, copt, slot, polish=copt.polish)
            costs[cm.name] = s.cost_rms_N
            params[cm.name] = {n: float(v) for n, v in zip(cm.param_names, s.theta, strict=True)}
            preds = s.evaluator.predict_runs(s.theta)
            nrmse[cm.name], thesis[cm.name] = {}, {}
            for run, pred, sl in zip(s.sim.runs, preds, s.sim.slices, strict=True):
                ref = s.sim.y[sl]
                nrmse[cm.name][run.name] = metrics.nrmse_pct(pred, ref)
                thesis[cm.name][run.name] = metrics.rms_error_pct(pred, ref)
        improvement = {
            name: ((c - fit.cost_rms_N) / c * 100.0 if c > 0 else 0.0)
            for name, c in costs.items() if name != model.name
        }
        comparison.append(ModelComparison(
            payload_kg=payload, model=model.name, cost_rms_N=costs, improvement_pct=improvement,
            parameters=params, nrmse_pct=nrmse, rms_error_pct=thesis,
        ))

    elapsed = time.perf_counter() - t0
    note = progress.budget_warning(elapsed)
    if note:
        report_warnings.append(note)
    progress.complete(load_cases[-1].cost_rms_N if load_cases else None)
    version, software = _versions()
    return FitReport(
        model=model.name,
        settings=options.to_dict(),
        load_cases=load_cases,
        comparison=comparison,
        version=version,
        software=software,
        inputs=[{
            "name": r.name, "sha256": r.sha256, "format": r.format, "source": r.raw.source,
            "payload_kg": r.payload_kg, "speed_kmh": r.speed_kmh, "n_samples": r.n_samples,
        } for r in runs],
        input_sha256={r.name: r.sha256 for r in runs},
        model_options={k: _plain(v) for k, v in model.options().items()},
        elapsed_s=time.perf_counter() - t0,
        warnings=report_warnings,
    )
