"""Fit hitch models to runs: one fit per load case, with oracle, polish, validation, comparison.

For each load case (the runs of one payload, all speeds together):

1. the optimum of each simpler model the model contains (:meth:`~model.hitch.HitchModel.nests`:
   the lag at zero delay, two-mode with equal sets) is found and put in the model's space;
2. the swarm (:func:`optim.pso.minimize`) searches the free parameters, its first restart seeded
   with those points, inside bounds that follow the data (the linear coefficients' box centred
   on their least-squares values, ``optim.solve``; the caller's bounds bind as given), on the
   exact sufficient-statistics cost for linear models, or on the simulator / separable cost
   for nonlinear ones (:mod:`optim.objective`);
3. :func:`optim.polish.polish` refines the best point by local least squares and gives standard
   errors, correlations, the condition number and identifiability warnings; the fit never ends
   above a nested model's optimum;
4. for models linear in their free coefficients the least-squares optimum
   (:mod:`optim.oracle`; within the caller's bounds, when given) is reported beside it, with
   the gap;
5. with ``objective="output-error"``, a swarm over the coefficients on the closed-loop cost,
   seeded with the equation-error optimum and never worse in the loop than it
   (:mod:`optim.output_error`); its coefficients are the fit's;
6. per-run scores (:mod:`optim.metrics`), leave-one-speed-out cross-validation, and the same
   procedure for each ``compare`` model on the same runs;
7. every fitted model (the primary and each compared one) in the closed loop of the load case,
   scored per run and summarised (:mod:`optim.closed_loop_metrics`), unless ``closed_loop`` is
   off.

A job is one unit per load case (steps 1-7 on its runs): :func:`plan_fit` decides the units,
:func:`fit_unit` runs one, :func:`assemble_report` puts their results together, so units can run
in one process (:func:`fit_runs`) or spread over several. Steps 1-4 for one model and one set of
runs are :func:`optim.solve.solve`; the time budget and
progress of the whole job are :mod:`optim.budget`. What a model contributes to the report beyond
its fit (identified combinations of parameters, hints on ill-conditioning) comes from the model
class, so nothing here depends on which model is fitted.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from importlib import metadata
from typing import Any

import numpy as np

from model.errors import RunFormatError
from model.hitch import HitchModel
from model.hitch.across_payload import AcrossPayloadModel
from model.jsonsafe import json_safe
from model.run import Run
from optim import across_payload, certify, metrics, oracle
from optim import polish as polish_mod
from optim import statistics as stats_mod
from optim.budget import PRIMARY_BUDGET_WEIGHT, ProgressCallback
from optim.budget import Job as _Job
from optim.choice import model_choice
from optim.closed_loop_metrics import LoopEvaluation, evaluate_closed_loop, loop_inputs
from optim.objective import build_simulator
from optim.options import (
    FitOptions,
    RunMeta,
    check,
    compare_model,
    group_by_payload,
)
from optim.output_error import fit_output_error
from optim.result import (
    AcrossPayloadFit,
    CrossValidationFold,
    FitCancelled,
    FitInputError,
    FitProgress,
    FitReport,
    LoadCaseFit,
    ModelComparison,
    PolishInfo,
)
from optim.solve import (
    Solved,
    bound_warnings,
    nested_summary,
    pso_info,
    solve,
    speed_groups,
    swarm_needed,
)
from optim.timings import Stopwatch, add_up

__all__ = [
    "FitCancelled",
    "FitInputError",
    "FitOptions",
    "FitPlan",
    "FitProgress",
    "FitReport",
    "UnitResult",
    "assemble_report",
    "fit_load_case",
    "fit_runs",
    "fit_unit",
    "group_by_payload",
    "plan_fit",
]

ORACLE_GAP_WARN_PCT = 0.1
"""A swarm further than this above the least-squares optimum gets a warning."""

ORACLE_BELOW_NOTE_PCT = 1e-6
"""A fitted cost further below the least-squares optimum than this (a nearly collinear design's
rounding) gets a warning explaining it."""

RESTART_SPREAD_WARN = 0.01
"""Restarts whose best costs differ by more than this fraction disagree (warning)."""


def _identified_combinations(model: HitchModel, free_names: Sequence[str], theta_free: np.ndarray,
                             unc: polish_mod.Uncertainty,
                             ) -> tuple[dict[str, dict[str, Any]], dict[tuple[str, str], str]]:
    """What the data determine of the model's pairs that are not separately identified.

    For each of :meth:`~model.hitch.HitchModel.identified_combinations` whose two parameters are
    free and correlated beyond :data:`optim.polish.CORRELATION_WARN`: its value at the fit, with
    the delta method's standard error ``sqrt(g' C g)`` (``g`` its gradient, ``C`` the pair's
    covariance, or the pseudo-inverse's when the covariance is not finite).

    Returns
    -------
    derived
        ``{name: {value, std_error, unit, description}}``.
    notes
        ``{(a, b): warning}`` replacing the generic correlation warning of the pair.
    """
    derived: dict[str, dict[str, Any]] = {}
    notes: dict[tuple[str, str], str] = {}
    for q in model.identified_combinations():
        if not all(n in free_names for n in q.of):
            continue
        i, j = free_names.index(q.of[0]), free_names.index(q.of[1])
        c = unc.correlation[i, j]
        if not (np.isfinite(c) and abs(c) > polish_mod.CORRELATION_WARN):
            continue
        x = np.array([theta_free[i], theta_free[j]], dtype=np.float64)
        value = q.value(x)
        g = q.gradient(x)
        cov = unc.covariance[np.ix_([i, j], [i, j])]
        if not np.all(np.isfinite(cov)):
            cov = unc.pseudo_covariance[np.ix_([i, j], [i, j])]
        var = float(g @ cov @ g)
        se = float(np.sqrt(var)) if np.isfinite(var) and var >= 0 else None
        derived[q.name] = {"value": value, "std_error": se, "unit": q.unit,
                           "description": q.description}
        notes[q.of] = q.note(float(c), value, se)
    return derived, notes


def _derived_quantities(model: HitchModel, theta: np.ndarray, free_names: Sequence[str],
                        unc: polish_mod.Uncertainty | None) -> dict[str, dict[str, Any]]:
    """The model's :meth:`~model.hitch.HitchModel.derived_quantities` at ``theta`` (all
    parameters, model order), with the delta method's standard error over the free ones among
    their arguments (``None`` without a covariance, or where the value is not finite)."""
    names = model.param_names
    out: dict[str, dict[str, Any]] = {}
    for q in model.derived_quantities():
        x = np.array([theta[names.index(n)] for n in q.of], dtype=np.float64)
        value = float(q.value(x))
        se = None
        if unc is not None and np.isfinite(value):
            g = np.asarray(q.gradient(x), dtype=np.float64)
            free = [k for k, n in enumerate(q.of) if n in free_names]
            idx = [free_names.index(q.of[k]) for k in free]
            cov = unc.covariance[np.ix_(idx, idx)]
            if not np.all(np.isfinite(cov)):
                cov = unc.pseudo_covariance[np.ix_(idx, idx)]
            var = float(g[free] @ cov @ g[free]) if free else 0.0
            se = float(np.sqrt(var)) if np.isfinite(var) and var >= 0 else None
        out[q.name] = {"value": value, "std_error": se, "unit": q.unit,
                       "description": q.description}
    return out


def fit_load_case(
    model: HitchModel,
    runs: Sequence[Run],
    options: FitOptions = FitOptions(),  # noqa: B008 - frozen, so a shared default is safe
    *,
    payload_kg: float | None = None,
    load_case: int = 0,
    progress: _Job | None = None,
    cache: stats_mod.StatisticsCache | None = None,
    clock: Stopwatch | None = None,
) -> LoadCaseFit:
    """Fit ``model`` to the runs of one load case (see the module docstring for the steps).

    Parameters
    ----------
    model
        The model, built.
    runs
        The load case's runs (all speeds).
    options
        :class:`FitOptions` (``model``, ``model_options`` and ``compare`` are not read here).
    payload_kg, load_case
        Which load case this is, for the result and the progress reports.
    progress
        The job this fit is part of (:class:`optim.budget.Job`); default a job of this load
        case alone, without a callback.
    cache, clock
        The per-run statistics of the job's linear models (:mod:`optim.statistics`) and the
        stopwatch of its stages (:mod:`optim.timings`); default new ones.

    Returns
    -------
    LoadCaseFit
    """
    t0 = time.perf_counter()
    if progress is None:
        n_speeds = len(speed_groups(runs))
        n_folds = (n_speeds if options.cross_validate and n_speeds >= 2
                   and swarm_needed(model, options.polish) else 0)
        n_oe = 1 if options.objective == "output-error" else 0
        progress = _Job(None, 1 + n_folds + n_oe, options, 1, t0,
                        total_weight=PRIMARY_BUDGET_WEIGHT + n_folds + n_oe)
    clock = clock or Stopwatch()
    cache = cache if cache is not None else stats_mod.StatisticsCache(clock)
    cache.prefer(model)
    cache.keep_inputs(model)
    slot = progress.swarm(stage="fit", load_case=load_case, payload_kg=payload_kg, model=model.name)
    s = solve(model, runs, options, slot, polish=options.polish, cache=cache, clock=clock)
    with clock.stage("polish"):
        fit = _primary_fit(model, runs, options, payload_kg, s)
    prepared = None
    if options.closed_loop:
        with clock.stage("closed_loop"):
            prepared = loop_inputs(model, runs, mode=options.loop_mode)
    if options.objective == "output-error":
        with clock.stage("output_error"):
            s = _output_error(model, runs, options, s, fit, prepared, progress, load_case,
                              payload_kg)
    with clock.stage("metrics"):
        fit.per_run = _per_run_metrics(s, runs, options, cache)
    cache.release_inputs()
    if options.closed_loop:
        with clock.stage("closed_loop"):
            ev = evaluate_closed_loop(model, s.theta, runs, mode=options.loop_mode,
                                      prepared=prepared)
            _attach_closed_loop(fit, ev)
    if options.cross_validate:
        if len(speed_groups(runs)) < 2:
            fit.warnings.append("cross-validation skipped: the load case has runs of a single speed")
        else:
            with clock.stage("cross_validation"):
                fit.cross_validation = [
                    CrossValidationFold(
                        held_out=label, speed_kmh=speed, nrmse_pct=sc["nrmse_pct"],
                        rmse_N=sc["rmse_N"], rms_error_pct=sc["rms_error_pct"], r2=sc["r2"],
                        parameters={n: float(v) for n, v in zip(model.param_names, theta,
                                                                 strict=True)})
                    for label, speed, theta, sc in _folds(model, runs, options, progress,
                                                          load_case, payload_kg, cache, clock)]
    fit.elapsed_s = time.perf_counter() - t0
    fit.timings = clock.record(fit.elapsed_s)
    return fit


def _output_error(model: HitchModel, runs: Sequence[Run], options: FitOptions, s: Solved,
                  fit: LoadCaseFit, prepared: tuple | None, progress: _Job, load_case: int,
                  payload_kg: float | None) -> Solved:
    """The output-error swarm from the equation-error solve ``s``; records it in ``fit`` and
    returns ``s`` with the coefficients kept (the equation-error ones when the loop cannot run
    or the swarm does not beat them)."""
    inputs, looped, without, reason = (prepared if prepared is not None
                                       else loop_inputs(model, runs, mode=options.loop_mode))
    if inputs is None:
        fit.output_error = {"available": False, "reason": reason}
        fit.warnings.append(f"output-error fit not possible ({reason}): the coefficients are "
                            "the equation-error ones")
        return s
    slot = progress.swarm(stage="output-error", load_case=load_case, payload_kg=payload_kg,
                          model=model.name)
    oe = fit_output_error(
        model, s.layout, s.theta, s.lower, s.upper, inputs, looped,
        particles=options.particles, iterations=options.iterations, seed=options.seed,
        ftol=options.ftol, stall_iterations=options.stall_iterations,
        time_budget_s=slot.begin(), callback=slot.on_iteration,
        window_s=options.window_s, weights=options.weights,
        speed_weight=options.output_error_speed_weight)
    slot.finish(oe.swarm)
    names = model.param_names
    fit.output_error = {**oe.to_dict(names), "equation_error_cost_rms_N": s.cost_rms_N}
    if without:
        fit.warnings.append(f"the output-error cost leaves out {len(without)} run(s) without "
                            f"the closed loop's inputs: {', '.join(without)}")
    if oe.equation_error_unstable:
        fit.warnings.append(f"the equation-error coefficients are unstable in the closed loop "
                            f"({oe.equation_error_unstable})"
                            + ("; the output-error swarm found stable ones" if oe.improved
                               else " and the output-error swarm found no stable coefficients"))
    if not oe.improved:
        if not oe.equation_error_unstable:
            fit.warnings.append("the output-error swarm did not beat the equation-error "
                                "coefficients in the closed loop: they are kept")
        return s
    theta_free = oe.theta[s.layout.free]
    fit.parameters = {n: float(v) for n, v in zip(names, oe.theta, strict=True)}
    fit.cost_rms_N = float(s.evaluator.cost_full(theta_free))
    return replace(s, theta=oe.theta, theta_free=theta_free, cost_rms_N=fit.cost_rms_N)


def _attach_closed_loop(fit: LoadCaseFit, ev: LoopEvaluation) -> None:
    """A load case's closed loop into its fit: per-run scores and the summary."""
    for p in fit.per_run:
        p.closed_loop = ev.per_run.get(p.name)
    fit.closed_loop = {k: v for k, v in ev.to_dict().items() if k != "per_run"}
    if not ev.available:
        fit.warnings.append(f"closed loop of {ev.model!r} not available: {ev.reason}")
    elif ev.summary and ev.summary["unstable"]:
        bad = [f"{n} ({d['reason']} at {d['unstable_at_s']:.3g} s)" if d.get("unstable_at_s")
               is not None else f"{n} ({d['reason']})"
               for n, d in ev.per_run.items() if d is not None and not d["stable"]]
        fit.warnings.append(f"the fitted {ev.model} model is unstable in the closed loop on "
                            f"{', '.join(bad)}")


def _comparison_loop(ev: LoopEvaluation) -> dict[str, Any]:
    return {"available": ev.available, "reason": ev.reason, "summary": ev.summary,
            "per_run": dict(ev.per_run)}


def _primary_fit(model: HitchModel, runs: Sequence[Run], options: FitOptions,
                 payload_kg: float | None, s: Solved) -> LoadCaseFit:
    """The report of the primary solve ``s`` (uncertainty, warnings, oracle, certificate); the
    per-run scores and folds are added by the caller."""
    names = model.param_names
    free_names = s.layout.free_names
    warnings: list[str] = []
    std = {n: None for n in names}
    corr: dict[str, dict[str, float]] = {}
    derived: dict[str, dict[str, Any]] = {}
    polish_info = None
    cond = None
    unc = None
    if s.polish is not None:
        unc = polish_mod.uncertainty(s.evaluator, s.theta_free, s.polish.jacobian)
        for j, n in enumerate(free_names):
            std[n] = float(unc.std_errors[j]) if np.isfinite(unc.std_errors[j]) else None
        corr = {a: {b: float(unc.correlation[i, j]) for j, b in enumerate(free_names)}
                for i, a in enumerate(free_names)}
        cond = unc.condition_number
        derived, notes = _identified_combinations(model, free_names, s.theta_free, unc)
        warnings += polish_mod.identifiability_warnings(free_names, unc, pair_notes=notes,
                                                        hints=model.conditioning_hints())
        polish_info = PolishInfo(
            success=s.polish.success, message=s.polish.message, nfev=s.polish.nfev,
            cost_before_rms_N=s.polish.cost_before_rms_N, cost_after_rms_N=s.polish.cost_rms_N,
            accepted=s.polish.accepted, condition_number=cond,
            residual_lag1_autocorrelation=unc.lag1_autocorrelation,
            std_error_inflation=unc.inflation, dof=unc.dof,
        )
    derived.update(_derived_quantities(model, s.theta, free_names, unc))
    nested = nested_summary(s)
    for n in nested:
        if n["excluded"]:
            warnings.append(f"the {n['model']} model this one contains ({n['where']}) is not "
                            f"inside this fit's space: {n['excluded']}; this fit may end above it")
    if s.fell_back_to:
        warnings.append(f"the search ended above the optimum of the {s.fell_back_to} model this "
                        "one contains; the fit was refined from that optimum instead")
    warnings += bound_warnings(s)
    sw = s.swarm
    cut = sum(r == "time" for r in sw.stop_reasons)
    if cut:
        warnings.append(
            f"the time budget cut {cut} of {len(sw.stop_reasons)} restarts of this fit short "
            f"(after {', '.join(str(i) for i, r in zip(sw.iterations, sw.stop_reasons, strict=True) if r == 'time')} "
            f"of {options.iterations} iterations): the swarm may not have converged"
            + ("; the polish refined its best" if s.polish is not None and s.polish.accepted else "")
        )
    # A restart seeded with a nested model's optimum can stay there; whether independent
    # searches agree is told by the unseeded ones.
    spread = sw.spread if not sw.seeded_restarts else sw.unseeded_spread
    if spread is not None and spread > RESTART_SPREAD_WARN * max(sw.cost, 1e-300):
        unseeded = [c for r, c in enumerate(sw.restart_costs) if r not in sw.seeded_restarts]
        warnings.append(
            f"the {len(unseeded)} {'unseeded ' if sw.seeded_restarts else ''}restarts disagree: "
            f"best costs {', '.join(f'{c:.6g}' for c in unseeded)} N; more particles or "
            "iterations may find a better optimum"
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
    fit = LoadCaseFit(
        payload_kg=payload_kg,
        runs=[r.name for r in runs],
        model=model.name,
        parameters={n: float(v) for n, v in zip(names, s.theta, strict=True)},
        std_errors=std,
        correlation=corr,
        cost_rms_N=s.cost_rms_N,
        oracle_cost_rms_N=oracle_cost,
        pso=pso_info(s, options),
        warnings=warnings,
        model_options={k: json_safe(v) for k, v in model.options().items()},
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
        n_samples=s.n_samples,
        nested=nested,
        certificate=certify.certificate(s),
    )
    if fit.certificate is not None and fit.certificate.get("beaten"):
        warnings.append(f"certificate of the nonlinear search: {fit.certificate['statement']}")
    return fit


def _per_run_metrics(s: Solved, runs: Sequence[Run], options: FitOptions,
                     cache: stats_mod.StatisticsCache) -> list:
    """The primary fit's per-run scores: its one pass over the samples after the statistics (the
    largest error needs the residual itself), on the designs kept from the statistics' pass."""
    kept = [cache.inputs(s.model, r, options.window_s) for r in runs] if s.sim is None else []
    if kept and all(k is not None for k in kept):
        out = []
        for run, (inp, mask) in zip(runs, kept, strict=True):
            # As the simulator predicts a whole run, then windows it (optim.predict does too).
            pred = s.model.predict_inputs(s.theta[None, :], inp)[0][mask]
            out.append(metrics.per_run_metrics(
                run.name, run.speed_kmh, pred, run.hitch_fx_N[mask],
                weight=float(options.weights.get(run.name, 1.0))))
        return out
    sim = s.sim if s.sim is not None else build_simulator(
        s.model, runs, window_s=options.window_s, weights=options.weights)
    # Whole runs predicted, then windowed: as optim.predict predicts a run, to the last bit.
    preds = [p[0][m] for p, m in zip(sim.predict(s.theta[None, :]), sim.masks, strict=True)]
    return [metrics.per_run_metrics(run.name, run.speed_kmh, pred, sim.y[sl],
                                    weight=float(options.weights.get(run.name, 1.0)))
            for run, pred, sl in zip(sim.runs, preds, sim.slices, strict=True)]


def _scores(model: HitchModel, runs: Sequence[Run], theta: np.ndarray, options: FitOptions,
            cache: stats_mod.StatisticsCache) -> dict[str, float]:
    """``nrmse_pct``, ``rmse_N``, ``rms_error_pct``, ``r2`` of ``theta`` on the pooled windowed
    samples of ``runs`` (unweighted): from the runs' statistics for a linear model."""
    if stats_mod.supports(model):
        return stats_mod.scores([cache.run(model, r, options.window_s) for r in runs],
                                theta[model.linear_index])
    sim = build_simulator(model, runs, window_s=options.window_s)
    pred, ref = sim.predict_windowed(theta[None, :])[0], sim.y
    return {"nrmse_pct": metrics.nrmse_pct(pred, ref), "rmse_N": metrics.rmse(pred, ref),
            "rms_error_pct": metrics.rms_error_pct(pred, ref), "r2": metrics.r2(pred, ref)}


def _folds(model: HitchModel, runs: Sequence[Run], options: FitOptions, progress: _Job,
           load_case: int, payload_kg: float | None, cache: stats_mod.StatisticsCache,
           clock: Stopwatch) -> list[tuple[str, float | None, np.ndarray, dict[str, float]]]:
    """Leave-one-speed-out folds of ``model`` on ``runs`` (none with a single speed): per
    held-out speed its label, speed, the parameters fitted to the other speeds and their scores
    on the held-out runs (:func:`_scores`). A linear model's fold is the load case's statistics
    without the held-out runs' (:mod:`optim.statistics`)."""
    out = []
    groups = speed_groups(runs)
    if len(groups) < 2:
        return out
    searched = swarm_needed(model, options.polish)
    for label, speed, held in groups:
        train = [r for r in runs if r not in held]
        slot = (progress.swarm(stage="cross-validation", load_case=load_case,
                               payload_kg=payload_kg, model=model.name) if searched else None)
        fold = solve(model, train, options, slot, polish=options.polish, cache=cache, clock=clock,
                     use_swarm=searched)
        out.append((label, speed, fold.theta, _scores(model, held, fold.theta, options, cache)))
    return out


def _versions() -> tuple[str, dict[str, str]]:
    def v(pkg: str) -> str:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return "unknown"

    own = v("hitchfit")
    return own, {"hitchfit": own, "numpy": np.__version__, "scipy": v("scipy"), "pyswarms": v("pyswarms")}


@dataclass
class FitPlan:
    """What a fit job will do, decided before any swarm runs (:func:`plan_fit`).

    A job is one *unit* per load case: its primary fit, the compared models and the
    cross-validation folds of both on its runs (:func:`fit_unit`); the units are independent,
    so they may run in any order, in one process or spread over several
    (:func:`assemble_report` puts their results together in load-case order).
    """

    runs: list[Run]
    options: FitOptions
    model: HitchModel
    groups: list[tuple[float | None, list[Run]]]
    """The load cases: payload (kg, ``None`` for a single group) and its runs."""
    compared: list[tuple[HitchModel, FitOptions]]
    """Each compared model with the options it is fitted with."""
    warnings: list[str]
    """The report's warnings known before fitting (compared-model notes, the runs' own)."""

    @property
    def across(self) -> bool:
        """Whether the job fits one model across payloads too (``payload_model="linear"``): its
        unit is the last, after one per load case, and it reads every load case's runs."""
        return self.options.payload_model == "linear"

    @property
    def n_units(self) -> int:
        return len(self.groups) + (1 if self.across else 0)

    def unit_runs(self, index: int) -> list[Run]:
        """The runs unit ``index`` reads."""
        if index == len(self.groups):
            return [r for _, members in self.groups for r in members]
        return list(self.groups[index][1])

    def unit_work(self, index: int) -> tuple[int, float]:
        """Swarms of unit ``index`` and their budget weight (:mod:`optim.budget`)."""
        if index == len(self.groups):
            n = across_payload.n_swarms(self.model, len(self.groups), self.options)
            return n, PRIMARY_BUDGET_WEIGHT + n - 1
        n_speeds = len(speed_groups(self.groups[index][1]))
        n_folds = n_speeds if self.options.cross_validate and n_speeds >= 2 else 0
        k = len(self.compared)
        # The compared models are cross-validated on the same folds, for the model choice; a
        # linear model's folds need no swarm (optim.solve.swarm_needed).
        searched = sum(swarm_needed(m, self.options.polish)
                       for m in (self.model, *(cm for cm, _ in self.compared)))
        n_oe = 1 if self.options.objective == "output-error" else 0
        return (1 + k + n_folds * searched + n_oe,
                PRIMARY_BUDGET_WEIGHT + k + n_folds * searched + n_oe)

    def job(self, callback: ProgressCallback | None, t0: float,
            units: Sequence[int] | None = None) -> _Job:
        """The progress and time budget of ``units`` (default all), started at ``t0``."""
        units = range(self.n_units) if units is None else units
        work = [self.unit_work(i) for i in units]
        return _Job(callback, sum(n for n, _ in work), self.options, self.n_units, t0,
                    total_weight=sum(w for _, w in work))

    def n_free(self) -> dict[str, int]:
        """Free parameters of the primary and each compared model (for the model choice)."""
        out = {self.model.name: self.model.n_params - len(self.options.fixed)}
        for cm, copt in self.compared:
            out[cm.name] = cm.n_params - len(copt.fixed)
        return out


@dataclass
class UnitResult:
    """What one unit of a job produced; plain data, so it can travel. A load case's unit has
    ``fit`` and ``comparison``; the across-payload unit has ``across`` only."""

    index: int
    fit: LoadCaseFit | None
    comparison: ModelComparison | None
    held_out: dict[str, list[tuple[str, float]]]
    """Per model, each cross-validation fold's label and held-out RMS error (N)."""
    across: AcrossPayloadFit | None = None


def plan_fit(runs: Sequence[Run], options: FitOptions = FitOptions()) -> FitPlan:  # noqa: B008
    """Check a fit request against its runs and decide its load cases and compared models.

    Raises
    ------
    FitInputError, model.errors.RunFormatError
        As :func:`fit_runs`.
    """
    runs = list(runs)
    # Channels are checked below as the runs are read (naming the file's channel), not here.
    model = check(options, [RunMeta.of_run(r, with_roles=False) for r in runs])
    groups = group_by_payload(runs, single_group=options.single_group)
    compared: list[tuple[HitchModel, FitOptions]] = []
    warnings: list[str] = []
    for name in dict.fromkeys(options.compare):
        if name == options.model:
            continue
        cm, note = compare_model(name, options.model_options)
        if note:
            warnings.append(note)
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
            warnings.append(f"{run.name}: {w}")
    if options.closed_loop:
        warnings += _loop_input_warnings(runs)
    return FitPlan(runs, options, model, groups, compared, warnings)


def _loop_input_warnings(runs: Sequence[Run]) -> list[str]:
    """One warning per kind of missing closed-loop input, naming its runs (their closed loop is
    null in the report)."""
    missing: dict[str, list[str]] = {}
    for run in runs:
        try:
            run.require("tyre_fx")
        except RunFormatError as exc:
            missing.setdefault(exc.message, []).append(run.name)
    return [f"no closed loop for {len(names)} run(s) ({', '.join(names)}): {why}"
            for why, names in missing.items()]


def fit_unit(plan: FitPlan, index: int, progress: _Job) -> UnitResult:
    """Fit unit ``index`` of ``plan``: its load case's primary fit, compared models and folds.

    Raises
    ------
    FitCancelled
        When the progress callback returned ``True``.
    """
    if index == len(plan.groups):
        return _fit_across_unit(plan, index, progress)
    t0 = time.perf_counter()
    model, payload, members = plan.model, *plan.groups[index]
    clock = Stopwatch()
    cache = stats_mod.StatisticsCache(clock)
    # The widest design first, so that narrower ones (compared models, the models nested in
    # them) can be its sub-blocks.
    models = [model, *(cm for cm, _ in plan.compared)]
    models += [n.model for m in models for n in m.nests()]
    for m in sorted(models, key=lambda m: -m.n_params):
        cache.prefer(m)
    fit = fit_load_case(model, members, plan.options, payload_kg=payload, load_case=index,
                        progress=progress, cache=cache, clock=clock)
    where = "all runs" if payload is None else f"{payload:g} kg"
    held_out = {model.name: [(f"{where}: {f.held_out}", f.rmse_N) for f in fit.cross_validation]}
    costs = {model.name: fit.cost_rms_N}
    params: dict[str, dict[str, float]] = {}
    built: dict[str, dict[str, Any]] = {}
    nrmse = {model.name: {p.name: p.nrmse_pct for p in fit.per_run}}
    thesis = {model.name: {p.name: p.rms_error_pct for p in fit.per_run}}
    loops: dict[str, dict[str, Any]] = {}
    if fit.closed_loop is not None:
        loops[model.name] = {"available": fit.closed_loop["available"],
                             "reason": fit.closed_loop["reason"],
                             "summary": fit.closed_loop["summary"],
                             "per_run": {p.name: p.closed_loop for p in fit.per_run}}
    for cm, copt in plan.compared:
        with clock.stage("comparison"):
            slot = progress.swarm(stage="compare", load_case=index, payload_kg=payload,
                                  model=cm.name)
            s = solve(cm, members, copt, slot, polish=copt.polish, cache=cache, clock=clock)
            costs[cm.name] = s.cost_rms_N
            params[cm.name] = {n: float(v) for n, v in zip(cm.param_names, s.theta, strict=True)}
            built[cm.name] = {k: json_safe(v) for k, v in cm.options().items()}
            nrmse[cm.name], thesis[cm.name] = {}, {}
            if s.sim is None:
                for run in members:
                    sc = _scores(cm, [run], s.theta, copt, cache)
                    nrmse[cm.name][run.name] = sc["nrmse_pct"]
                    thesis[cm.name][run.name] = sc["rms_error_pct"]
            else:
                preds = s.evaluator.predict_runs(s.theta)
                for run, pred, sl in zip(s.sim.runs, preds, s.sim.slices, strict=True):
                    nrmse[cm.name][run.name] = metrics.nrmse_pct(pred, s.sim.y[sl])
                    thesis[cm.name][run.name] = metrics.rms_error_pct(pred, s.sim.y[sl])
            if plan.options.closed_loop:
                with clock.stage("closed_loop"):
                    # not remembered: only the primary's loop is plotted
                    loops[cm.name] = _comparison_loop(evaluate_closed_loop(
                        cm, s.theta, members, mode=plan.options.loop_mode, remember=False))
            held_out[cm.name] = []
            if fit.cross_validation:
                held_out[cm.name] = [
                    (f"{where}: {label}", sc["rmse_N"])
                    for label, _, _, sc in _folds(cm, members, copt, progress, index, payload,
                                                  cache, clock)]
    improvement = {
        name: ((c - fit.cost_rms_N) / c * 100.0 if c > 0 else 0.0)
        for name, c in costs.items() if name != model.name
    }
    comparison = ModelComparison(
        payload_kg=payload, model=model.name, cost_rms_N=costs, improvement_pct=improvement,
        parameters=params, nrmse_pct=nrmse, rms_error_pct=thesis, model_options=built,
        closed_loop=loops,
    )
    fit.timings = clock.record(time.perf_counter() - t0)
    return UnitResult(index, fit, comparison, held_out)


def _fit_across_unit(plan: FitPlan, index: int, progress: _Job) -> UnitResult:
    """The across-payload unit: the joint fit over every load case, then its folds by payload."""
    model = AcrossPayloadModel(plan.model)
    aopt, notes = across_payload.across_options(plan.options, plan.model)
    clock = Stopwatch()
    cache = stats_mod.StatisticsCache(clock)
    # The loop runs one load case's tractor: the per-load-case fits carry it, not the lines.
    aopt = replace(aopt, closed_loop=False, objective="equation-error")
    fit = fit_load_case(model, plan.unit_runs(index), replace(aopt, cross_validate=False),
                        payload_kg=None, load_case=index, progress=progress, cache=cache,
                        clock=clock)
    across = across_payload.across_payload_fit(model, plan.groups, aopt, fit, progress,
                                               load_case=index, notes=notes, cache=cache)
    return UnitResult(index, None, None, {}, across=across)


def assemble_report(plan: FitPlan, units: Sequence[UnitResult], *, elapsed_s: float,
                    warnings: Sequence[str] = ()) -> FitReport:
    """The report of ``plan`` from its units' results (any order; one per load case).

    ``warnings`` are added after the plan's (for example the time budget's).
    """
    by_index = {u.index: u for u in units}
    missing = [i for i in range(plan.n_units) if i not in by_index]
    if missing or len(by_index) != len(units):
        raise ValueError(f"one result per load case expected; missing {missing}, "
                         f"got {sorted(u.index for u in units)}")
    ordered = [by_index[i] for i in range(len(plan.groups))]
    across = by_index[len(plan.groups)].across if plan.across else None
    options, model, runs = plan.options, plan.model, plan.runs
    held_out: dict[str, list[tuple[str, float]]] = {model.name: []}
    for cm, _ in plan.compared:
        held_out[cm.name] = []
    for u in ordered:
        for name, folds in u.held_out.items():
            held_out[name] += folds
    choice = model_choice(held_out, plan.n_free()) if options.cross_validate else None
    version, software = _versions()
    return FitReport(
        model=model.name,
        settings=options.to_dict(),
        load_cases=[u.fit for u in ordered],
        comparison=[u.comparison for u in ordered],
        version=version,
        software=software,
        inputs=[{
            "name": r.name, "sha256": r.sha256, "format": r.format, "source": r.raw.source,
            "payload_kg": r.payload_kg, "speed_kmh": r.speed_kmh, "n_samples": r.n_samples,
            "dt_s": r.dt_s,
        } for r in runs],
        input_sha256={r.name: r.sha256 for r in runs},
        model_options={k: json_safe(v) for k, v in model.options().items()},
        elapsed_s=elapsed_s,
        warnings=[*plan.warnings, *warnings],
        model_choice=choice,
        across_payload=None if across is None else _compared(across, [u.fit for u in ordered]),
        timings=add_up([u.fit.timings for u in ordered]
                       + ([across.fit.timings] if across is not None else []), elapsed_s),
    )


def _compared(across: AcrossPayloadFit, load_cases: Sequence[LoadCaseFit]) -> AcrossPayloadFit:
    rows = across_payload.compare_with_load_cases(across, load_cases)
    return replace(across, comparison=rows,
                   warnings=[*across.warnings, *across_payload.comparison_warnings(rows)])


def fit_runs(
    runs: Sequence[Run],
    options: FitOptions = FitOptions(),  # noqa: B008 - frozen, so a shared default is safe
    *,
    callback: ProgressCallback | None = None,
) -> FitReport:
    """Fit ``options.model`` to ``runs``, one fit per load case (payload), in this process.

    :func:`plan_fit`, then :func:`fit_unit` for each load case in turn, then
    :func:`assemble_report`.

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
    plan = plan_fit(runs, options)
    progress = plan.job(callback, t0)
    units = [fit_unit(plan, i, progress) for i in range(plan.n_units)]
    note = progress.budget_warning(time.perf_counter() - t0)
    last = next((u.fit for u in reversed(units) if u.fit is not None), None)
    progress.complete(last.cost_rms_N if last is not None else None)
    return assemble_report(plan, units, elapsed_s=time.perf_counter() - t0,
                           warnings=[note] if note else [])
