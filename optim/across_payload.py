"""One model across payloads: its joint fit, its leave-one-payload-out validation, and how it
compares with the per-load-case fits (fit option ``payload_model="linear"``).

The model (:class:`model.hitch.across_payload.AcrossPayloadModel`) is the base model with every
linear coefficient a line in the semitrailer mass; it is fitted by the same engine as a load case
(:func:`optim.fit.fit_load_case` on the runs of every payload together), and validated by
fitting it without each payload in turn and scoring it on the payload left out: the question
an engineer asks of it is how well it predicts a load that was not simulated.

The request's ``fixed`` values name the base model's parameters: a fixed linear coefficient is
the same at every payload (its line flat at that value); a fixed nonlinear one is shared as it
is. ``bounds`` on nonlinear parameters carry over; bounds on linear coefficients do not (a bound
on a coefficient is not a bound on its line's intercept or slope), and the report says so.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from model.hitch import HitchModel
from model.hitch.across_payload import AcrossPayloadModel, line_names
from model.run import Run
from optim import metrics
from optim.budget import Job
from optim.objective import build_simulator
from optim.options import FitOptions
from optim.result import AcrossPayloadFit, LoadCaseFit, PayloadFold
from optim.solve import solve, swarm_needed
from optim.statistics import StatisticsCache

__all__ = ["FOLDS_WARN_FACTOR", "MIN_PAYLOADS_FOR_FOLDS", "across_options",
           "across_payload_fit", "compare_with_load_cases", "comparison_warnings", "n_swarms"]

MIN_PAYLOADS_FOR_FOLDS = 3
"""Fewest payloads for leave-one-payload-out: a fold must keep two to fit a line through."""


def across_options(options: FitOptions, base: HitchModel) -> tuple[FitOptions, list[str]]:
    """The options the across-payload model is fitted with, and notes on what did not carry.

    No compared models and no leave-one-speed-out folds (its own folds are by payload).
    """
    linear = {p.name for p in base.parameters if p.linear}
    fixed: dict[str, float] = {}
    for name, value in options.fixed.items():
        if name in linear:
            a, b = line_names(name)
            fixed[a], fixed[b] = float(value), 0.0
        else:
            fixed[name] = float(value)
    bounds = {k: v for k, v in options.bounds.items() if k not in linear}
    notes = []
    dropped = sorted(set(options.bounds) & linear)
    if dropped:
        notes.append(f"the bounds on {', '.join(dropped)} do not apply to the model across "
                     "payloads (a bound on a coefficient is not one on its line's intercept or "
                     "slope): it was fitted without them")
    # cross_validate stays as asked: it says whether to fold by payload; the joint fit itself
    # never folds by speed (optim.fit passes it a copy without).
    return dataclasses.replace(options, fixed=fixed, bounds=bounds, compare=()), notes


def n_swarms(base: HitchModel, n_payloads: int, options: FitOptions) -> int:
    """Swarms of the across-payload unit: its fit, and a fold per payload when there are folds
    and they need a swarm (:func:`optim.solve.swarm_needed`)."""
    folds = n_payloads if options.cross_validate and n_payloads >= MIN_PAYLOADS_FOR_FOLDS else 0
    return 1 + (folds if swarm_needed(AcrossPayloadModel(base), options.polish) else 0)


def _scored(model: HitchModel, runs: Sequence[Run], theta: np.ndarray, options: FitOptions):
    sim = build_simulator(model, runs, window_s=options.window_s)
    pred = sim.predict_windowed(theta[None, :])[0]
    per_run = [metrics.per_run_metrics(run.name, run.speed_kmh, pred[sl], sim.y[sl],
                                       weight=float(options.weights.get(run.name, 1.0)))
               for run, sl in zip(sim.runs, sim.slices, strict=True)]
    return per_run, metrics.nrmse_pct(pred, sim.y), metrics.rmse(pred, sim.y)


def across_payload_fit(model: AcrossPayloadModel, groups: Sequence[tuple[float | None, list[Run]]],
                       options: FitOptions, fit: LoadCaseFit, progress: Job, *, load_case: int,
                       notes: Sequence[str] = (),
                       cache: StatisticsCache | None = None) -> AcrossPayloadFit:
    """The across-payload result of ``fit`` (the model's joint fit over every run of
    ``groups``), with its leave-one-payload-out folds fitted here.

    Parameters
    ----------
    model
        The across-payload model ``fit`` is of.
    groups
        The load cases: ``(payload_kg, runs)``, at least two.
    options
        What ``fit`` was fitted with (:func:`across_options`); ``cross_validate`` from the
        request says whether to fold.
    fit
        The joint fit (:func:`optim.fit.fit_load_case`).
    progress
        The job (:mod:`optim.budget`): the folds are :func:`n_swarms` ``- 1`` swarms of it.
    load_case
        The unit's index in the job's progress reports.
    notes
        Warnings to carry (from :func:`across_options`).
    cache
        The unit's statistics of the runs (:class:`optim.statistics.StatisticsCache`), so the
        folds of a linear model read no sample again.

    Returns
    -------
    AcrossPayloadFit
        Without ``comparison``, which needs the per-load-case fits
        (:func:`compare_with_load_cases`).
    """
    warnings = list(notes)
    runs = [r for _, members in groups for r in members]
    masses = [float(model.semitrailer_mass_kg(members[0])) for _, members in groups]
    folds: list[PayloadFold] = []
    if options.cross_validate:
        if len(groups) < MIN_PAYLOADS_FOR_FOLDS:
            warnings.append(f"leave-one-payload-out skipped: {len(groups)} payloads; a fold "
                            f"needs {MIN_PAYLOADS_FOR_FOLDS - 1} left to fit a line through")
        else:
            fold_options = dataclasses.replace(options, cross_validate=False)
            searched = swarm_needed(model, fold_options.polish)
            for (payload, held), m2 in zip(groups, masses, strict=True):
                train = [r for r in runs if r not in held]
                slot = progress.swarm(stage="cross-validation", load_case=load_case,
                                      payload_kg=None, model=model.name)
                s = solve(model, train, fold_options, slot, polish=fold_options.polish,
                          cache=cache, use_swarm=searched)
                per_run, nrmse, rmse = _scored(model, held, s.theta, fold_options)
                folds.append(PayloadFold(
                    payload_kg=float(payload), semitrailer_mass_kg=m2, per_run=per_run,
                    nrmse_pct=nrmse, rmse_N=rmse,
                    parameters={n: float(v) for n, v in zip(model.param_names, s.theta,
                                                            strict=True)}))
    return AcrossPayloadFit(fit=fit, trailer_tare_kg=float(model.base.trailer_tare_kg),
                            payloads_kg=[float(p) for p, _ in groups],
                            semitrailer_masses_kg=masses, leave_one_payload_out=folds,
                            warnings=warnings)


def _pooled_nrmse(per_run: Sequence[Any]) -> float | None:
    """NRMSE (%) over several runs' samples together, from their per-run scores."""
    n = np.array([p.n_samples for p in per_run], dtype=float)
    if not per_run or n.sum() == 0:
        return None
    mse = np.array([p.rmse_N for p in per_run]) ** 2
    ref = np.array([p.rms_reference_N for p in per_run]) ** 2
    denom = float(np.sum(n * ref))
    return float(100.0 * np.sqrt(np.sum(n * mse) / denom)) if denom > 0 else None


FOLDS_WARN_FACTOR = 3.0
"""Leave-one-payload-out errors more than this many times the load cases' own cross-validation
errors get a warning."""


def comparison_warnings(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The warning when the folds by payload are far worse than the folds by speed."""
    pairs = [(r["payload_kg"], r["leave_one_payload_out_nrmse_pct"], r["per_load_case_cv_nrmse_pct"])
             for r in rows if r["leave_one_payload_out_nrmse_pct"] is not None
             and r["per_load_case_cv_nrmse_pct"] is not None]
    bad = [(p, a, b) for p, a, b in pairs if a > FOLDS_WARN_FACTOR * b]
    if not bad:
        return []
    listed = ", ".join(f"{p:g} kg {a:.3g} % against {b:.3g} %" for p, a, b in bad)
    return [f"leave-one-payload-out errors far above the load cases' own cross-validation "
            f"({listed}): the lines through the payloads left in are poorly determined (each "
            "load case's coefficients are correlated), and the lines through all of them rest "
            "on one payload more; check predictions at a payload not fitted against a run "
            "simulated there, and fit more payloads to narrow it"]


def compare_with_load_cases(across: AcrossPayloadFit,
                            load_cases: Sequence[LoadCaseFit]) -> list[dict[str, Any]]:
    """Per payload, the across-payload model's scores beside the per-load-case fit's."""
    folds = {round(f.payload_kg, 6): f for f in across.leave_one_payload_out}
    fitted = across.fit.per_run_by_name()
    out = []
    for lc in load_cases:
        if lc.payload_kg is None:
            continue
        fold = folds.get(round(lc.payload_kg, 6))
        cv = [f.nrmse_pct for f in lc.cross_validation if np.isfinite(f.nrmse_pct)]
        out.append({
            "payload_kg": lc.payload_kg,
            "leave_one_payload_out_nrmse_pct": None if fold is None else fold.nrmse_pct,
            "per_load_case_cv_nrmse_pct": float(np.mean(cv)) if cv else None,
            "per_load_case_nrmse_pct": _pooled_nrmse(lc.per_run),
            "across_payload_nrmse_pct": _pooled_nrmse([fitted[n] for n in lc.runs
                                                       if n in fitted]),
        })
    return out
