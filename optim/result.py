"""The result of a fit: plain dataclasses with fields, serialised to ``report.json``.

Like scipy's ``OptimizeResult``, a :class:`FitReport` has named fields rather than a dict of
surprises. :meth:`FitReport.to_dict` gives a JSON-safe dict (floats, ints, strings, lists, dicts,
``None``; non-finite floats become ``None``) with the keys below, and
:meth:`FitReport.from_dict` reads it back.

Layout of ``report.json``::

    {
      "schema_version": 1,
      "model": "velocity", "model_options": {...}, "settings": {...FitOptions...},
      "version": "0.1.0", "software": {"hitchfit": ..., "numpy": ..., "scipy": ..., "pyswarms": ...},
      "inputs": [{"name", "sha256", "format", "source", "payload_kg", "speed_kmh", "n_samples",
                  "dt_s"}],
      "input_sha256": {run name: sha256},
      "load_cases": [LoadCaseFit...],
      "comparison": [ModelComparison...],
      "elapsed_s": ...
    }

Per load case (:class:`LoadCaseFit`): ``payload_kg``, ``runs``, ``model``, ``parameters``,
``std_errors``, ``correlation``, ``cost_rms_N``, ``oracle_cost_rms_N``, ``pso`` (``particles``,
``iterations_run``, ``restarts``, ``seed``, ``best_costs``, ``history``), ``warnings``,
``cross_validation`` (``[{held_out, nrmse_pct, ...}]``), ``per_run``
(``[{name, speed_kmh, rms_model_N, rms_reference_N, rms_error_pct, rmse_N, nrmse_pct, r2,
max_abs_error_N}]``), and more (units, bounds, fixed parameters, condition number, oracle gap,
polish, elapsed time).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from model.jsonsafe import json_safe

__all__ = [
    "REPORT_SCHEMA_VERSION",
    "AcrossPayloadFit",
    "CrossValidationFold",
    "FitCancelled",
    "FitInputError",
    "FitProgress",
    "FitReport",
    "LoadCaseFit",
    "ModelComparison",
    "PSOInfo",
    "PayloadFold",
    "PerRunMetrics",
    "PolishInfo",
]


REPORT_SCHEMA_VERSION = 1
"""``schema_version`` of ``report.json``: bumped by a change that removes or renames a field (an
added field does not bump it); see ``docs/report-schema.md``."""


class FitInputError(ValueError):
    """A bad fit request: a run without a payload, an unknown parameter in bounds or fixed, an
    unknown model, an empty load case... The message says what to change."""


class FitCancelled(Exception):
    """The progress callback asked to stop; raised within one PSO iteration of the request."""


def _float_or_none(value: Any) -> float | None:
    return None if value is None else float(value)


@dataclass
class PerRunMetrics:
    """How well the fitted model reproduces one run (over the fitted window).

    Attributes
    ----------
    name, speed_kmh
        The run and its initial speed.
    rms_model_N, rms_reference_N
        RMS of the predicted and of the measured F_xh.
    rms_error_pct
        The thesis's Table 3 metric ``|RMS_model - RMS_ref| / RMS_model x 100``: compares
        magnitudes only (two signals of equal RMS but different shape score 0 %).
    rmse_N
        RMS of the residual ``model - reference``.
    nrmse_pct
        ``rmse_N / rms_reference_N x 100``.
    r2
        Coefficient of determination of the waveform.
    max_abs_error_N
        Largest absolute residual.
    n_samples
        Samples scored.
    weight
        The run's weight in the objective.
    closed_loop
        The fitted model in the closed loop on this run (:mod:`optim.closed_loop_metrics`):
        ``fx_nrmse_pct``, ``speed_rmse_mps``, ``stop_distance_error_m`` (``None`` when the loop
        or the record does not stop), ``stable``, and for an unstable loop its ``reason`` and
        ``unstable_at_s`` (the scores then ``None``); ``None`` when the run was not looped (no
        tyre forces, a model the loop does not support, the closed loop turned off).
    """

    name: str
    speed_kmh: float | None
    rms_model_N: float
    rms_reference_N: float
    rms_error_pct: float
    rmse_N: float
    nrmse_pct: float
    r2: float
    max_abs_error_N: float
    n_samples: int = 0
    weight: float = 1.0
    closed_loop: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        return json_safe(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PerRunMetrics:
        return cls(
            name=str(d["name"]),
            speed_kmh=_float_or_none(d.get("speed_kmh")),
            rms_model_N=_nan_if_none(d["rms_model_N"]),
            rms_reference_N=_nan_if_none(d["rms_reference_N"]),
            rms_error_pct=_nan_if_none(d["rms_error_pct"]),
            rmse_N=_nan_if_none(d["rmse_N"]),
            nrmse_pct=_nan_if_none(d["nrmse_pct"]),
            r2=_nan_if_none(d["r2"]),
            max_abs_error_N=_nan_if_none(d["max_abs_error_N"]),
            n_samples=int(d.get("n_samples", 0)),
            weight=float(d.get("weight", 1.0)),
            closed_loop=None if d.get("closed_loop") is None else dict(d["closed_loop"]),
        )


def _nan_if_none(value: Any) -> float:
    return float("nan") if value is None else float(value)


@dataclass
class PSOInfo:
    """What the particle swarm did in one load case.

    Attributes
    ----------
    particles
        Swarm size.
    iterations_run
        Iterations over all restarts.
    restarts
        Number of independent swarms (each with its own seed).
    seed
        The fit's seed; restart ``r`` used ``restart_seeds[r]``, derived from it.
    best_costs
        Best cost (weighted RMS residual, N) of each restart.
    history
        ``history[r][i]``: best cost after iteration ``i`` of restart ``r`` (N).
    iterations_per_restart
        Iterations each restart ran before its stop.
    stop_reasons
        Per restart: ``"stall"`` (no relative improvement above ``ftol`` over
        ``stall_iterations``), ``"iterations"`` (budget) or ``"time"`` (time budget).
    restart_seeds
        Seed of each restart.
    best_restart
        Index of the restart whose best was kept.
    spread_cost_rms_N
        ``max(best_costs) - min(best_costs)``: 0 when every restart found the same optimum.
    n_dims
        Dimensions searched (free parameters, fixed ones removed; in the separable mode only the
        nonlinear ones).
    mode
        ``"sufficient-statistics"`` (linear model: exact cost from X'WX, X'Wy, y'Wy),
        ``"simulator"`` (full residual through the load-case simulator) or ``"separable"``
        (PSO over the nonlinear parameters, least squares for the linear ones per particle).
    log_scaled
        Parameters the swarm searched by their logarithm (positive bounds more than a decade
        apart, e.g. the lag's ``wn``); the polish refined them the same way.
    options
        The swarm's constants: ``w``, ``c1``, ``c2``, ``bh_strategy``, ``ftol``,
        ``stall_iterations``, ``max_iterations``, ``time_budget_s`` (this swarm's share of the
        job's budget, ``None`` without one), ``space``, ``log_dims``.
    elapsed_s
        Wall time of the swarm(s).
    objective_s
        Of which spent evaluating the objective (the rest is pyswarms' bookkeeping).
    fast_path_cost_error
        Separable search of a lagged model only (``None`` otherwise): the relative difference
        between the swarm's best cost, from the normal equations of the runs' statistics
        (``docs/fitting.md``, "The lagged model's fast normal equations"), and the exact cost
        at that point, from the simulator's predictions. The reported costs are the exact ones.
    """

    particles: int
    iterations_run: int
    restarts: int
    seed: int
    best_costs: list[float] = field(default_factory=list)
    history: list[list[float]] = field(default_factory=list)
    iterations_per_restart: list[int] = field(default_factory=list)
    stop_reasons: list[str] = field(default_factory=list)
    restart_seeds: list[int] = field(default_factory=list)
    best_restart: int = 0
    spread_cost_rms_N: float = 0.0
    n_dims: int = 0
    mode: str = ""
    log_scaled: list[str] = field(default_factory=list)
    options: dict[str, Any] = field(default_factory=dict)
    elapsed_s: float = 0.0
    objective_s: float = 0.0
    fast_path_cost_error: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return json_safe(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PSOInfo:
        return cls(
            particles=int(d["particles"]),
            iterations_run=int(d["iterations_run"]),
            restarts=int(d["restarts"]),
            seed=int(d["seed"]),
            best_costs=[_nan_if_none(c) for c in d.get("best_costs", [])],
            history=[[_nan_if_none(c) for c in h] for h in d.get("history", [])],
            iterations_per_restart=[int(i) for i in d.get("iterations_per_restart", [])],
            stop_reasons=[str(s) for s in d.get("stop_reasons", [])],
            restart_seeds=[int(s) for s in d.get("restart_seeds", [])],
            best_restart=int(d.get("best_restart", 0)),
            spread_cost_rms_N=_nan_if_none(d.get("spread_cost_rms_N", 0.0)),
            n_dims=int(d.get("n_dims", 0)),
            mode=str(d.get("mode", "")),
            log_scaled=[str(n) for n in d.get("log_scaled", [])],
            options=dict(d.get("options", {})),
            elapsed_s=float(d.get("elapsed_s", 0.0)),
            objective_s=float(d.get("objective_s", 0.0)),
            fast_path_cost_error=(None if d.get("fast_path_cost_error") is None
                                  else float(d["fast_path_cost_error"])),
        )


@dataclass
class PolishInfo:
    """The local least-squares refinement from the PSO best.

    Attributes
    ----------
    success, message, nfev
        From :func:`scipy.optimize.least_squares`.
    cost_before_rms_N, cost_after_rms_N
        Objective at the PSO best and after polishing; the better of the two is reported.
    accepted
        Whether the polished point was kept (it is unless it made the cost worse).
    condition_number
        Of the Jacobian at the reported parameters with unit-norm columns (huge: parameters not
        separately identifiable).
    residual_lag1_autocorrelation
        Lag-1 autocorrelation of the residual (pooled over runs).
    std_error_inflation
        Factor applied to the covariance for that autocorrelation, ``(1 + rho) / (1 - rho)``
        (1 for white residuals): samples of a smooth residual are not independent evidence.
    dof
        Degrees of freedom of the residual variance (samples minus free parameters).
    """

    success: bool
    message: str
    nfev: int
    cost_before_rms_N: float
    cost_after_rms_N: float
    accepted: bool
    condition_number: float | None = None
    residual_lag1_autocorrelation: float | None = None
    std_error_inflation: float | None = None
    dof: int = 0

    def to_dict(self) -> dict[str, Any]:
        return json_safe(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PolishInfo:
        return cls(
            success=bool(d["success"]),
            message=str(d.get("message", "")),
            nfev=int(d.get("nfev", 0)),
            cost_before_rms_N=_nan_if_none(d.get("cost_before_rms_N")),
            cost_after_rms_N=_nan_if_none(d.get("cost_after_rms_N")),
            accepted=bool(d.get("accepted", False)),
            condition_number=_float_or_none(d.get("condition_number")),
            residual_lag1_autocorrelation=_float_or_none(d.get("residual_lag1_autocorrelation")),
            std_error_inflation=_float_or_none(d.get("std_error_inflation")),
            dof=int(d.get("dof", 0)),
        )


@dataclass
class CrossValidationFold:
    """Leave-one-speed-out: fit the load case without ``held_out``, score it on ``held_out``.

    Attributes
    ----------
    held_out
        Name of the held-out run (all runs of that speed when several share it).
    speed_kmh
        Its initial speed.
    nrmse_pct, rmse_N, rms_error_pct, r2
        Scores on the held-out run with the coefficients fitted on the others.
    parameters
        The coefficients fitted without it.
    """

    held_out: str
    nrmse_pct: float
    speed_kmh: float | None = None
    rmse_N: float | None = None
    rms_error_pct: float | None = None
    r2: float | None = None
    parameters: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return json_safe(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CrossValidationFold:
        return cls(
            held_out=str(d["held_out"]),
            nrmse_pct=_nan_if_none(d["nrmse_pct"]),
            speed_kmh=_float_or_none(d.get("speed_kmh")),
            rmse_N=_float_or_none(d.get("rmse_N")),
            rms_error_pct=_float_or_none(d.get("rms_error_pct")),
            r2=_float_or_none(d.get("r2")),
            parameters={k: _nan_if_none(v) for k, v in d.get("parameters", {}).items()},
        )


@dataclass
class LoadCaseFit:
    """The fit of one model to the runs of one load case (all speeds together).

    Attributes
    ----------
    payload_kg
        The load case (``None`` for a single group of runs without payloads).
    runs
        Names of the runs fitted together.
    model, model_options
        Hitch model name and the options it was built with.
    parameters
        Name -> value for every parameter of the model, fixed ones included, in model order.
    units
        Name -> SI unit.
    std_errors
        Name -> standard error (``None`` for fixed parameters or where the Jacobian is singular).
    correlation
        ``correlation[a][b]`` between free parameters ``a`` and ``b``.
    cost_rms_N
        The objective at ``parameters``: (weighted) RMS of the F_xh residual over all samples,
        recomputed from the full residual.
    oracle_cost_rms_N, oracle_parameters, oracle_gap_pct
        The least-squares optimum for models linear in their coefficients, and
        ``(cost_rms_N - oracle_cost_rms_N) / oracle_cost_rms_N x 100``; ``None`` for nonlinear
        models.
    oracle_rounding_rms_N
        Bound on the rounding error of ``oracle_cost_rms_N`` (N): with a nearly collinear design
        the optimum's coefficients are huge and cancel, and costs closer than this are equal.
    derived
        Identifiable combinations of parameters, name -> ``{value, std_error, unit,
        description}``: the model's derived quantities (the lag's natural frequency ``wn = 2 zeta /
        tau``, delta-method standard error) and its identified combinations of parameters too
        correlated to be told apart.
    pso_cost_rms_N, pso_oracle_gap_pct
        The swarm's best before polishing (recomputed from the full residual), and its gap to the
        oracle in percent: the measure of whether the swarm itself found the optimum.
    pso
        :class:`PSOInfo`.
    polish
        :class:`PolishInfo`, ``None`` when polishing was skipped.
    condition_number
        Of the scaled Jacobian at ``parameters``.
    warnings
        Plain-language warnings (identifiability, bounds hit, PSO far from the oracle...).
    cross_validation
        Leave-one-speed-out folds.
    per_run
        :class:`PerRunMetrics` for each run.
    bounds
        Name -> ``[low, high]`` searched (fixed parameters absent).
    fixed
        Name -> value of the parameters held fixed.
    n_samples
        Samples in the objective.
    elapsed_s
        Wall time of this load case (PSO, polish, oracle, cross-validation).
    nested
        The models this one contains, each ``{model, where, cost_rms_N, parameters,
        cost_below_N, excluded}``: the nested model's optimum on the same runs (its own
        ``parameters``), its cost as a point of this model, and how far the fit ended below it
        (``cost_below_N >= 0``: the fit never ends above it; ``None`` with ``excluded`` saying
        why when a fixed value or a user's bound keeps the point out of the fit's space).
    certificate
        How far the nonlinear search can be trusted (``None`` for a fit with nothing nonlinear
        free): see :func:`optim.certify.certificate`.
    timings
        Where this load case's time went: wall seconds per stage (``statistics``, ``swarms``,
        ``polish``, ``metrics``, ``cross_validation``, ``comparison``, ``other``) and ``total``,
        each second counted in one stage (:mod:`optim.timings`); the compared models and their
        folds on these runs included.
    executor
        Where this load case was fitted: ``{"backend": "local" | "dask", "worker": ...}``, the
        worker being the local process id or the Dask worker's address, as a string (``None``
        when the caller did not say, as for the engine called directly).
    closed_loop
        The fitted coefficients in the closed loop of this load case (``None`` with the closed
        loop turned off): ``model``, ``mode``, ``available``, ``reason`` (why not, when not
        available), ``summary`` (runs looped, stable, unstable, without inputs; mean and largest
        F_xh NRMSE, speed RMSE and absolute stopping-distance error), ``without_inputs`` (run ->
        the missing channel); the per-run scores are in ``per_run[i].closed_loop``.
    output_error
        The output-error fit (fit option ``objective="output-error"``; ``None`` otherwise):
        ``available`` and ``reason``, ``iterations``, ``evaluations``, ``rejected`` (reason ->
        particle evaluations rejected for an unstable loop), ``cost_equation_error`` and
        ``cost_output_error`` (closed-loop cost, N, of the equation-error coefficients and of
        the reported ones; ``None`` for an unstable loop), ``improvement_pct``, ``improved``,
        ``equation_error_parameters``, ``equation_error_cost_rms_N`` (their open-loop cost),
        ``runs``, ``speed_weight_N_per_mps``, ``history``, ``bounds``, ``elapsed_s``, ``loop_s``.
        ``parameters``, ``cost_rms_N`` and ``per_run`` are then the output-error coefficients'
        (open-loop scores), while ``std_errors``, ``oracle_*``, ``polish``, ``pso`` and
        ``cross_validation`` stay the equation-error fit's.
    """

    payload_kg: float | None
    runs: list[str]
    model: str
    parameters: dict[str, float]
    std_errors: dict[str, float | None]
    correlation: dict[str, dict[str, float]]
    cost_rms_N: float
    oracle_cost_rms_N: float | None
    pso: PSOInfo
    warnings: list[str] = field(default_factory=list)
    cross_validation: list[CrossValidationFold] = field(default_factory=list)
    per_run: list[PerRunMetrics] = field(default_factory=list)
    model_options: dict[str, Any] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    oracle_parameters: dict[str, float] | None = None
    oracle_gap_pct: float | None = None
    oracle_rounding_rms_N: float | None = None
    derived: dict[str, dict[str, Any]] = field(default_factory=dict)
    pso_cost_rms_N: float | None = None
    pso_oracle_gap_pct: float | None = None
    polish: PolishInfo | None = None
    condition_number: float | None = None
    bounds: dict[str, list[float]] = field(default_factory=dict)
    fixed: dict[str, float] = field(default_factory=dict)
    n_samples: int = 0
    elapsed_s: float = 0.0
    nested: list[dict[str, Any]] = field(default_factory=list)
    certificate: dict[str, Any] | None = None
    timings: dict[str, float] = field(default_factory=dict)
    executor: dict[str, str] | None = None
    closed_loop: dict[str, Any] | None = None
    output_error: dict[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return json_safe(d)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LoadCaseFit:
        return cls(
            payload_kg=_float_or_none(d.get("payload_kg")),
            runs=[str(r) for r in d["runs"]],
            model=str(d["model"]),
            parameters={k: _nan_if_none(v) for k, v in d["parameters"].items()},
            std_errors={k: _float_or_none(v) for k, v in d.get("std_errors", {}).items()},
            correlation={
                a: {b: _nan_if_none(v) for b, v in row.items()}
                for a, row in d.get("correlation", {}).items()
            },
            cost_rms_N=_nan_if_none(d["cost_rms_N"]),
            oracle_cost_rms_N=_float_or_none(d.get("oracle_cost_rms_N")),
            pso=PSOInfo.from_dict(d["pso"]),
            warnings=[str(w) for w in d.get("warnings", [])],
            cross_validation=[CrossValidationFold.from_dict(f) for f in d.get("cross_validation", [])],
            per_run=[PerRunMetrics.from_dict(p) for p in d.get("per_run", [])],
            model_options=dict(d.get("model_options", {})),
            units={k: str(v) for k, v in d.get("units", {}).items()},
            oracle_parameters=(
                None if d.get("oracle_parameters") is None
                else {k: _nan_if_none(v) for k, v in d["oracle_parameters"].items()}
            ),
            oracle_gap_pct=_float_or_none(d.get("oracle_gap_pct")),
            oracle_rounding_rms_N=_float_or_none(d.get("oracle_rounding_rms_N")),
            derived={
                k: {"value": _nan_if_none(v.get("value")),
                    "std_error": _float_or_none(v.get("std_error")),
                    "unit": str(v.get("unit", "")), "description": str(v.get("description", ""))}
                for k, v in d.get("derived", {}).items()
            },
            pso_cost_rms_N=_float_or_none(d.get("pso_cost_rms_N")),
            pso_oracle_gap_pct=_float_or_none(d.get("pso_oracle_gap_pct")),
            polish=None if d.get("polish") is None else PolishInfo.from_dict(d["polish"]),
            condition_number=_float_or_none(d.get("condition_number")),
            bounds={k: [float(v[0]), float(v[1])] for k, v in d.get("bounds", {}).items()},
            fixed={k: float(v) for k, v in d.get("fixed", {}).items()},
            n_samples=int(d.get("n_samples", 0)),
            elapsed_s=float(d.get("elapsed_s", 0.0)),
            nested=[dict(n) for n in d.get("nested", [])],
            certificate=None if d.get("certificate") is None else dict(d["certificate"]),
            timings={k: float(v) for k, v in d.get("timings", {}).items()},
            executor=(None if d.get("executor") is None
                      else {str(k): str(v) for k, v in d["executor"].items()}),
            closed_loop=None if d.get("closed_loop") is None else dict(d["closed_loop"]),
            output_error=None if d.get("output_error") is None else dict(d["output_error"]),
        )

    def per_run_by_name(self) -> dict[str, PerRunMetrics]:
        return {p.name: p for p in self.per_run}


@dataclass
class ModelComparison:
    """Cost of each model on the same runs of one load case.

    Attributes
    ----------
    payload_kg
        The load case.
    model
        The primary model (the one in ``load_cases``).
    cost_rms_N
        Model name -> its fitted cost (primary included).
    improvement_pct
        Compared model name -> how much lower the primary's cost is:
        ``(cost[other] - cost[model]) / cost[other] x 100`` (positive: the primary is better; for
        ``legacy`` against ``velocity`` this is what the velocity term buys).
    parameters
        Compared model name -> its fitted coefficients.
    nrmse_pct
        Model name -> run name -> NRMSE (%).
    rms_error_pct
        Model name -> run name -> the thesis's metric (%).
    model_options
        Compared model name -> the options it was built with (``get_model(name, **options)``
        rebuilds it): the primary's when it takes them, else its defaults. Plots predict with
        these rather than guessing.
    closed_loop
        Model name (the primary included) -> its fitted coefficients in the closed loop of this
        load case: ``available``, ``reason``, ``summary`` and ``per_run`` (run name -> scores as
        :attr:`PerRunMetrics.closed_loop`, ``None`` for a run not looped); empty with the
        closed loop turned off.
    """

    payload_kg: float | None
    model: str
    cost_rms_N: dict[str, float]
    improvement_pct: dict[str, float]
    parameters: dict[str, dict[str, float]] = field(default_factory=dict)
    nrmse_pct: dict[str, dict[str, float]] = field(default_factory=dict)
    rms_error_pct: dict[str, dict[str, float]] = field(default_factory=dict)
    model_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    closed_loop: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return json_safe(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ModelComparison:
        def nested(x: Mapping[str, Any]) -> dict[str, dict[str, float]]:
            return {a: {b: _nan_if_none(v) for b, v in row.items()} for a, row in x.items()}

        return cls(
            payload_kg=_float_or_none(d.get("payload_kg")),
            model=str(d["model"]),
            cost_rms_N={k: _nan_if_none(v) for k, v in d["cost_rms_N"].items()},
            improvement_pct={k: _nan_if_none(v) for k, v in d.get("improvement_pct", {}).items()},
            parameters=nested(d.get("parameters", {})),
            nrmse_pct=nested(d.get("nrmse_pct", {})),
            rms_error_pct=nested(d.get("rms_error_pct", {})),
            model_options={k: dict(v) for k, v in d.get("model_options", {}).items()},
            closed_loop={k: dict(v) for k, v in (d.get("closed_loop") or {}).items()},
        )


@dataclass
class PayloadFold:
    """Leave-one-payload-out: the across-payload model fitted without one payload, scored on it.

    Attributes
    ----------
    payload_kg, semitrailer_mass_kg
        The held-out load case.
    per_run
        Its runs' scores with the coefficients fitted on the other payloads.
    nrmse_pct, rmse_N
        Over all its runs' samples together.
    parameters
        The coefficients fitted without it.
    """

    payload_kg: float
    semitrailer_mass_kg: float
    per_run: list[PerRunMetrics]
    nrmse_pct: float
    rmse_N: float
    parameters: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return json_safe(dataclasses.asdict(self))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PayloadFold:
        return cls(
            payload_kg=float(d["payload_kg"]),
            semitrailer_mass_kg=float(d["semitrailer_mass_kg"]),
            per_run=[PerRunMetrics.from_dict(p) for p in d.get("per_run", [])],
            nrmse_pct=_nan_if_none(d["nrmse_pct"]),
            rmse_N=_nan_if_none(d["rmse_N"]),
            parameters={k: _nan_if_none(v) for k, v in d.get("parameters", {}).items()},
        )


@dataclass
class AcrossPayloadFit:
    """One model across payloads (fit option ``payload_model="linear"``).

    Every linear coefficient of the base model is ``theta_k(m2) = theta_k_0 + theta_k_m2 m2``
    with ``m2`` the semitrailer mass (tare + payload); the nonlinear ones are shared.

    Attributes
    ----------
    fit
        The joint fit over every load case's runs (parameters ``A21_0``, ``A21_m2``, ...; its
        ``payload_kg`` is ``None``).
    trailer_tare_kg
        The tare ``m2`` is formed with.
    payloads_kg, semitrailer_masses_kg
        The fitted load cases; predictions outside their range carry a warning.
    leave_one_payload_out
        One fold per payload (none with fewer than three payloads: a line fitted to one payload
        is not determined).
    comparison
        Per payload: ``payload_kg``, ``leave_one_payload_out_nrmse_pct`` (this model, the
        payload unseen), ``per_load_case_cv_nrmse_pct`` (the mean of that load case's own
        leave-one-speed-out folds, ``None`` without them), ``per_load_case_nrmse_pct`` and
        ``across_payload_nrmse_pct`` (fitted on it: the per-load-case fit's and this model's).
    warnings
        About this fit.
    """

    fit: LoadCaseFit
    trailer_tare_kg: float
    payloads_kg: list[float]
    semitrailer_masses_kg: list[float]
    leave_one_payload_out: list[PayloadFold] = field(default_factory=list)
    comparison: list[dict[str, Any]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return json_safe(d)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AcrossPayloadFit:
        return cls(
            fit=LoadCaseFit.from_dict(d["fit"]),
            trailer_tare_kg=float(d["trailer_tare_kg"]),
            payloads_kg=[float(p) for p in d["payloads_kg"]],
            semitrailer_masses_kg=[float(m) for m in d["semitrailer_masses_kg"]],
            leave_one_payload_out=[PayloadFold.from_dict(f)
                                   for f in d.get("leave_one_payload_out", [])],
            comparison=[dict(c) for c in d.get("comparison", [])],
            warnings=[str(w) for w in d.get("warnings", [])],
        )


@dataclass
class FitReport:
    """Everything a fit produced, one :class:`LoadCaseFit` per load case.

    Attributes
    ----------
    model, model_options
        The primary model.
    settings
        The :class:`optim.fit.FitOptions` used, as a dict (and the resolved defaults).
    load_cases
        One fit per payload, ascending.
    comparison
        Per load case, the cost of the primary and of each ``compare`` model.
    version
        hitchfit's version.
    software
        Package -> version of what computed it (hitchfit, numpy, scipy, pyswarms).
    inputs
        Per run: ``name``, ``sha256``, ``format``, ``source``, ``payload_kg``, ``speed_kmh``,
        ``n_samples``, ``dt_s`` (the sample interval, which an exported lag's filter needs).
    input_sha256
        Run name -> sha256 of its file(s).
    elapsed_s
        Wall time of the whole fit.
    warnings
        Warnings about the whole job (e.g. a run's own warnings carried through, or the time
        budget cutting swarms short).
    model_choice
        Which model the held-out data prefer (:func:`optim.choice.model_choice`): the fitted
        and compared models ranked by leave-one-speed-out error, paired differences with
        standard errors, and whether extra parameters pay for themselves; ``None`` without
        cross-validation or without a compared model.
    across_payload
        The one model across payloads (``payload_model="linear"``), else ``None``.
    timings
        Where the job's time went: wall seconds per stage (:data:`optim.timings.STAGES`:
        ``reading`` and ``writing`` added by whoever reads the runs and writes the report, the
        others summed over the load cases), ``other`` and ``total`` (the fit's wall time plus
        reading and writing). Load cases fitted in parallel can make the stages add up to more
        than the total.
    """

    model: str
    settings: dict[str, Any]
    load_cases: list[LoadCaseFit]
    comparison: list[ModelComparison] = field(default_factory=list)
    version: str = ""
    software: dict[str, str] = field(default_factory=dict)
    inputs: list[dict[str, Any]] = field(default_factory=list)
    input_sha256: dict[str, str] = field(default_factory=dict)
    model_options: dict[str, Any] = field(default_factory=dict)
    elapsed_s: float = 0.0
    warnings: list[str] = field(default_factory=list)
    model_choice: dict[str, Any] | None = None
    across_payload: AcrossPayloadFit | None = None
    timings: dict[str, float] = field(default_factory=dict)

    def set_timing(self, stage: str, seconds: float) -> None:
        """Record the seconds of a stage outside the fit (``reading``, ``writing``) in
        :attr:`timings`, its ``total`` following (setting it again replaces it)."""
        t = self.timings
        before = t.get(stage, 0.0)
        t[stage] = float(seconds)
        t["total"] = t.get("total", 0.0) - before + float(seconds)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return {"schema_version": REPORT_SCHEMA_VERSION, **json_safe(d)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FitReport:
        return cls(
            model=str(d["model"]),
            settings=dict(d.get("settings", {})),
            load_cases=[LoadCaseFit.from_dict(lc) for lc in d["load_cases"]],
            comparison=[ModelComparison.from_dict(c) for c in d.get("comparison", [])],
            version=str(d.get("version", "")),
            software={k: str(v) for k, v in d.get("software", {}).items()},
            inputs=[dict(i) for i in d.get("inputs", [])],
            input_sha256={k: str(v) for k, v in d.get("input_sha256", {}).items()},
            model_options=dict(d.get("model_options", {})),
            elapsed_s=float(d.get("elapsed_s", 0.0)),
            warnings=[str(w) for w in d.get("warnings", [])],
            model_choice=None if d.get("model_choice") is None else dict(d["model_choice"]),
            across_payload=(None if d.get("across_payload") is None
                            else AcrossPayloadFit.from_dict(d["across_payload"])),
            timings={k: float(v) for k, v in d.get("timings", {}).items()},
        )

    def load_case(self, payload_kg: float | None) -> LoadCaseFit:
        """The fit of the load case ``payload_kg``.

        Raises
        ------
        KeyError
            With the payloads present.
        """
        for lc in self.load_cases:
            if lc.payload_kg == payload_kg or (
                lc.payload_kg is not None and payload_kg is not None
                and abs(lc.payload_kg - payload_kg) < 1e-6
            ):
                return lc
        have = ", ".join(str(lc.payload_kg) for lc in self.load_cases)
        raise KeyError(f"no load case with payload {payload_kg} kg; have {have}")


@dataclass(frozen=True)
class FitProgress:
    """What a progress callback receives after every PSO iteration.

    Attributes
    ----------
    fraction
        Share of the whole job done, 0..1, non-decreasing (all load cases, restarts, compared
        models and cross-validation folds, counted in PSO iterations of their budgets: a restart
        that stops early skips the rest of its share); exactly 1 in the final call.
    load_case, n_load_cases
        Index of the current load case (0-based) and how many there are.
    payload_kg
        The current load case's payload.
    model
        The model being fitted (the primary or a compared one).
    restart, n_restarts
        Current restart (0-based) and how many per swarm.
    iteration, max_iterations
        Iterations done in this restart (1-based after the first) and its budget.
    best_cost_rms_N
        Best cost of this swarm so far (N).
    elapsed_s
        Since the fit began.
    stage
        ``"fit"``, ``"compare"``, ``"cross-validation"`` or ``"output-error"`` (the closed-loop
        swarm of ``objective="output-error"``); ``"done"`` in the one final call
        after the whole job, whose ``fraction`` is exactly 1 (the fraction never decreases).
    """

    fraction: float
    load_case: int
    n_load_cases: int
    payload_kg: float | None
    model: str
    restart: int
    iteration: int
    best_cost_rms_N: float
    elapsed_s: float
    n_restarts: int = 1
    max_iterations: int = 0
    stage: str = "fit"

    def to_dict(self) -> dict[str, Any]:
        return json_safe(dataclasses.asdict(self))
