"""A finished fit in use: its model predicting F_xh on runs, fitted or new.

:class:`FittedModel` is read from a fit's report (``report.json`` or the dict a service stores),
checked for what a prediction needs (the model, its options, one coefficient set per load case
whose names are the model's parameters), and rebuilt with :func:`model.hitch.get_model`. A run
gets the coefficients of the load case of its payload; a run of another payload gets the fit's
model across payloads when it has one (``payload_model="linear"``: the coefficients on their
lines at the run's semitrailer mass, with a warning outside the fitted range), and is otherwise
refused with a :class:`PredictionError` naming the fitted payloads; a run that lacks a channel
the model needs is refused naming the channel.

A prediction covers the whole run (a lag starts at its first sample). Its scores are those of the
report (:func:`optim.metrics.per_run_metrics`) over the fit's window (``settings.window_s``), and
for the runs the fit was fitted on they are computed along the same path as the fit's, so they
equal the report's ``per_run`` entries exactly: the same prediction
(:meth:`~model.hitch.HitchModel.predict_inputs`, with a lag's step kernel as long as the longest
run of the load case, as the fit's simulator makes it), the same window, the same run weight.

A run with the closed loop's inputs (the tractor's tyre forces, and a measured F_xh to compare
with) also gets the coefficients' closed-loop scores on it (:mod:`optim.closed_loop_metrics`,
in the report's ``loop_mode``); a run without them gets ``closed_loop`` ``None`` and a warning
saying why.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.errors import RunFormatError
from model.hitch import HitchModel, StepKernel, get_model
from model.hitch.across_payload import AcrossPayloadModel
from model.run import DEFAULT_CHANNELS, Run
from model.vehicle import semitrailer_mass_kg
from optim import metrics
from optim.closed_loop_metrics import evaluate_closed_loop
from optim.options import FitRequestError
from optim.result import FitReport, LoadCaseFit, PerRunMetrics

__all__ = [
    "FittedModel",
    "PredictionError",
    "ReportError",
    "RunPrediction",
    "predictions_document",
]


class PredictionError(FitRequestError):
    """A run the fitted model cannot predict: its payload is not a fitted load case
    (``kind="payload-not-fitted"``, ``details["fitted_payloads_kg"]``), it has no payload
    (``"no-payload"``), or it lacks a channel the model needs (``"missing-channel"``,
    ``details["roles"]``); ``field`` is ``"runs"``."""


class ReportError(ValueError):
    """A report that cannot be used: not a fit report, or one that lacks (or no longer matches)
    what a prediction or an export needs. The message names what is missing and what to do."""


def _payload_text(payload_kg: float | None) -> str:
    return "all runs (no payload)" if payload_kg is None else f"{payload_kg:g} kg"


def _require_keys(d: Any, keys: Sequence[str], where: str) -> None:
    if not isinstance(d, Mapping):
        raise ReportError(f"{where} is not a JSON object; is this a hitchfit report.json?")
    missing = [k for k in keys if k not in d]
    if missing:
        raise ReportError(f"{where} lacks {', '.join(repr(k) for k in missing)}: it is not a "
                          "complete hitchfit fit report (report.json of 'hitchfit fit' or "
                          "GET /fits/{id}/report)")


def _check_report(report: Mapping[str, Any]) -> None:
    _require_keys(report, ("model", "load_cases"), "the report")
    if not isinstance(report["load_cases"], list) or not report["load_cases"]:
        raise ReportError("the report has no load cases: the fit produced no coefficients")
    for i, lc in enumerate(report["load_cases"]):
        _require_keys(lc, ("payload_kg", "runs", "parameters"), f"load case {i} of the report")
        if not isinstance(lc["parameters"], Mapping):
            raise ReportError(f"load case {i} of the report: 'parameters' is not an object")
        # from_dict reads these too; a clear message beats its KeyError
        _require_keys(lc, ("model", "cost_rms_N", "pso"), f"load case {i} of the report")


@dataclass
class RunPrediction:
    """The fitted model on one run.

    Attributes
    ----------
    name, payload_kg, speed_kmh
        The run.
    load_case_payload_kg
        The load case whose coefficients predicted it (``None`` for the model across payloads).
    predicted_by
        ``"load-case"`` or ``"across-payload"``.
    semitrailer_mass_kg
        Tare + the run's payload (``None`` without a payload).
    fitted
        Whether the run is one of those the load case was fitted on (same name and bytes).
    parameters
        The coefficients used (for the model across payloads: the base model's, on their lines
        at the run's semitrailer mass).
    time_s, measured_N, predicted_N
        The whole run: sample times, measured F_xh (``None`` where the run has none), the
        prediction.
    metrics
        The report's per-run scores over the fit's window; ``None`` without a measured F_xh.
    window_s
        The fit's window (relative to brake onset), ``None`` for whole runs.
    warnings
        What the caller should know about this prediction.
    closed_loop
        The coefficients in the closed loop on this run (the report's ``per_run[].closed_loop``
        scores: ``fx_nrmse_pct``, ``speed_rmse_mps``, ``stop_distance_error_m``, ``stable``, and
        ``reason``, ``unstable_at_s`` when unstable); ``None`` when the run lacks the loop's
        inputs or the model is not supported in the loop (a warning says which).
    """

    name: str
    payload_kg: float | None
    speed_kmh: float | None
    load_case_payload_kg: float | None
    semitrailer_mass_kg: float | None
    fitted: bool
    parameters: dict[str, float]
    time_s: np.ndarray
    measured_N: np.ndarray | None
    predicted_N: np.ndarray
    metrics: PerRunMetrics | None
    window_s: tuple[float | None, float | None] | None
    warnings: list[str] = field(default_factory=list)
    predicted_by: str = "load-case"
    closed_loop: dict[str, Any] | None = None

    @property
    def residual_N(self) -> np.ndarray | None:
        """``predicted - measured`` (``None`` without a measured F_xh)."""
        return None if self.measured_N is None else self.predicted_N - self.measured_N

    def to_dict(self, *, series: bool = True) -> dict[str, Any]:
        """JSON-safe (non-finite floats ``None``); ``series`` adds the sample arrays."""
        from model.jsonsafe import json_safe

        out: dict[str, Any] = {
            "name": self.name,
            "payload_kg": self.payload_kg,
            "speed_kmh": self.speed_kmh,
            "load_case_payload_kg": self.load_case_payload_kg,
            "predicted_by": self.predicted_by,
            "semitrailer_mass_kg": self.semitrailer_mass_kg,
            "fitted": self.fitted,
            "parameters": self.parameters,
            "n_samples": int(self.time_s.size),
            "window_s": None if self.window_s is None else list(self.window_s),
            "metrics": None if self.metrics is None else self.metrics.to_dict(),
            "closed_loop": self.closed_loop,
            "warnings": list(self.warnings),
        }
        if series:
            residual = self.residual_N
            out["series"] = {
                "time_s": self.time_s,
                "measured_N": self.measured_N,
                "predicted_N": self.predicted_N,
                "residual_N": residual,
            }
        return json_safe(out)

    def series_rows(self) -> list[tuple[float, float | None, float, float | None]]:
        """``(time_s, measured_N, predicted_N, residual_N)`` per sample."""
        residual = self.residual_N
        return [(float(self.time_s[i]),
                 None if self.measured_N is None else float(self.measured_N[i]),
                 float(self.predicted_N[i]),
                 None if residual is None else float(residual[i]))
                for i in range(self.time_s.size)]


class FittedModel:
    """The model of a fit report, ready to predict.

    Parameters
    ----------
    report
        The report dict (``report.json``); see :meth:`from_report`.

    Attributes
    ----------
    report
        As a :class:`~optim.result.FitReport`.
    model
        The hitch model, built with the report's model options.
    window_s
        The fit's window.
    weights
        The fit's run weights.
    """

    def __init__(self, report: Mapping[str, Any]) -> None:
        _check_report(report)
        self.report_dict = report
        self.report = FitReport.from_dict(report)
        options = dict(report.get("model_options") or {})
        try:
            self.model: HitchModel = get_model(self.report.model, **options)
        except KeyError as exc:
            raise ReportError(f"the report's model: {exc.args[0]}") from None
        except ValueError as exc:
            raise ReportError(f"the report's model options {options} no longer build "
                              f"{self.report.model!r}: {exc}") from None
        names = self.model.param_names
        for lc in self.report.load_cases:
            have = tuple(lc.parameters)
            if set(have) != set(names):
                raise ReportError(
                    f"load case {_payload_text(lc.payload_kg)} of the report has parameters "
                    f"{', '.join(have)} but model {self.model.name!r} (options {options}) now has "
                    f"{', '.join(names)}; the report was written by hitchfit "
                    f"{self.report.version or '(unknown version)'}: fit the runs again")
        settings = self.report.settings or {}
        window = settings.get("window_s")
        self.window_s: tuple[float | None, float | None] | None = (
            None if window is None else (window[0], window[1]))
        self.weights: dict[str, float] = {str(k): float(v)
                                          for k, v in (settings.get("weights") or {}).items()}
        self._inputs = {str(i.get("name")): i for i in self.report.inputs}
        self.loop_mode = str(settings.get("loop_mode") or "tyre-forces")
        self.across_model: AcrossPayloadModel | None = None
        if self.report.across_payload is not None:
            self.across_model = AcrossPayloadModel(self.model)
            have = tuple(self.report.across_payload.fit.parameters)
            if set(have) != set(self.across_model.param_names):
                raise ReportError(
                    f"the report's model across payloads has parameters {', '.join(have)} but "
                    f"now has {', '.join(self.across_model.param_names)}: fit the runs again")

    @classmethod
    def from_report(cls, report: Mapping[str, Any]) -> FittedModel:
        """The fitted model of ``report``.

        Raises
        ------
        ReportError
            The report lacks the model, its load cases or their coefficients, or its coefficient
            names are not the model's (a report of an older parametrisation), named.
        """
        return cls(report)

    @property
    def fitted_payloads_kg(self) -> list[float | None]:
        return [lc.payload_kg for lc in self.report.load_cases]

    def theta(self, lc: LoadCaseFit) -> np.ndarray:
        """The coefficient vector of a load case in the model's parameter order."""
        return np.array([lc.parameters[n] for n in self.model.param_names], dtype=np.float64)

    def load_case_for(self, run: Run) -> LoadCaseFit:
        """The load case whose coefficients predict ``run``.

        Raises
        ------
        PredictionError
            The run's payload is not a fitted load case, or it has none and the fit has several.
        """
        cases = self.report.load_cases
        if len(cases) == 1 and cases[0].payload_kg is None:
            return cases[0]
        fitted = ", ".join(_payload_text(p) for p in self.fitted_payloads_kg)
        if run.payload_kg is None:
            raise PredictionError(
                f"run {run.name!r} has no payload, so no load case of the fit can be chosen for "
                f"it (fitted payloads: {fitted}); name it BRmmsss, give payload_kg (CLI "
                "--payload-kg, upload form field payload_kg)", field="runs", kind="no-payload",
                run=run.name, fitted_payloads_kg=self.fitted_payloads_kg)
        for lc in cases:
            if lc.payload_kg is not None and abs(lc.payload_kg - run.payload_kg) < 1e-6:
                return lc
        if self.report.across_payload is not None:
            return self.report.across_payload.fit
        raise PredictionError(
            f"run {run.name!r} has a payload of {run.payload_kg:g} kg, which is not a load case "
            f"of this fit (fitted payloads: {fitted}) and the fit has no across-payload model; "
            "predict a run of a fitted payload, or fit its payload too",
            field="runs", kind="payload-not-fitted", run=run.name, payload_kg=run.payload_kg,
            fitted_payloads_kg=self.fitted_payloads_kg)

    def _check_channels(self, run: Run) -> None:
        for role in self.model.required_roles():
            try:
                run.require(role)
            except RunFormatError as exc:
                channel = DEFAULT_CHANNELS.get("speed" if role == "displacement" else role, role)
                raise PredictionError(
                    f"run {run.name!r} ({run.raw.source}) has no channel for {role} (by default "
                    f"the file's {channel}), which model {self.model.name!r} needs: {exc.message}",
                    field="runs", kind="missing-channel", run=run.name, source=run.raw.source,
                    roles=[role]) from None

    def is_fitted_run(self, run: Run, lc: LoadCaseFit) -> bool:
        """Whether ``run`` is one of the runs ``lc`` was fitted on (by name, and by its bytes'
        sha256 where the report records it)."""
        if run.name not in lc.runs:
            return False
        digest = self.report.input_sha256.get(run.name)
        return digest is None or digest == run.sha256

    def _kernel_length(self, run: Run, lc: LoadCaseFit, fitted: bool) -> int:
        # The fit's simulator builds one kernel per sample rate for the load case's longest run;
        # the same length gives the same FFT and so the report's numbers to the last bit.
        if not fitted:
            return run.n_samples
        lengths = [int(self._inputs[n].get("n_samples") or 0) for n in lc.runs if n in self._inputs]
        return max([run.n_samples, *lengths])

    def predict_run(self, run: Run) -> RunPrediction:
        """The fitted model on ``run`` (see the module docstring).

        Raises
        ------
        PredictionError
            No fitted load case for the run's payload, or a channel the model needs is missing.
        RunFormatError
            The run cannot give the model its inputs for another reason (named).
        """
        lc = self.load_case_for(run)
        self._check_channels(run)
        across = self.report.across_payload is not None and lc is self.report.across_payload.fit
        warnings: list[str] = []
        if across:
            model: HitchModel = self.across_model
            fitted = False
            theta = np.array([lc.parameters[n] for n in model.param_names])[None, :]
            m2 = self.across_model.semitrailer_mass_kg(run)
            parameters = self.across_model.coefficients_at(theta[0], m2)
            masses = self.report.across_payload.semitrailer_masses_kg
            payloads = self.report.across_payload.payloads_kg
            warnings.append(f"payload {run.payload_kg:g} kg is not a fitted load case: predicted "
                            "by the model across payloads")
            if not min(masses) - 1e-6 <= m2 <= max(masses) + 1e-6:
                warnings.append(
                    f"payload {run.payload_kg:g} kg (semitrailer mass {m2:g} kg) is outside the "
                    f"fitted payloads {min(payloads):g}-{max(payloads):g} kg (semitrailer "
                    f"{min(masses):g}-{max(masses):g} kg): the lines are extrapolated")
        else:
            model = self.model
            fitted = self.is_fitted_run(run, lc)
            theta = self.theta(lc)[None, :]
            parameters = dict(lc.parameters)
        inputs = model.prepare(run)
        kernel = None
        if model.n_dynamic:
            theta_dyn = theta[:, model.nonlinear_index][:, : model.n_dynamic]
            kernel = StepKernel(model.response_kernel(theta_dyn, inputs.dt_s,
                                                      self._kernel_length(run, lc, fitted)))
        predicted = model.predict_inputs(theta, inputs, kernel=kernel)[0]
        scores = None
        measured = run.hitch_fx_N
        if measured is not None:
            mask = (np.ones(run.n_samples, dtype=bool) if self.window_s is None
                    else run.window(*self.window_s))
            if mask.any():
                scores = metrics.per_run_metrics(
                    run.name, run.speed_kmh, predicted[mask], measured[mask],
                    weight=float(self.weights.get(run.name, 1.0)) if fitted else 1.0)
            else:
                warnings.append(f"the fit's window {self.window_s} s after brake onset holds no "
                                "sample of this run: no scores")
        else:
            warnings.append("the run has no measured F_xh: no scores")
        loop = None
        if measured is not None:
            # the base model with the coefficients used (on their lines for the model across
            # payloads): the tractor in the loop is this run's
            theta_loop = np.array([parameters[n] for n in self.model.param_names])
            ev = evaluate_closed_loop(self.model, theta_loop, [run], mode=self.loop_mode)
            loop = ev.per_run.get(run.name)
            if scores is not None:
                scores.closed_loop = loop  # as the report's per_run entry carries it
            if not ev.available:
                warnings.append("no closed-loop scores: "
                                + (ev.without_inputs.get(run.name) or ev.reason or "not looped"))
        else:
            warnings.append("the run has no measured F_xh: no closed-loop scores")
        return RunPrediction(
            name=run.name, payload_kg=run.payload_kg, speed_kmh=run.speed_kmh,
            load_case_payload_kg=None if across else lc.payload_kg,
            semitrailer_mass_kg=(None if run.payload_kg is None
                                 else semitrailer_mass_kg(run.payload_kg, model.trailer_tare_kg)),
            fitted=fitted, parameters=parameters, time_s=np.asarray(run.time_s),
            measured_N=None if measured is None else np.asarray(measured),
            predicted_N=predicted, metrics=scores, window_s=self.window_s, warnings=warnings,
            predicted_by="across-payload" if across else "load-case", closed_loop=loop)

    def predict(self, runs: Sequence[Run]) -> list[RunPrediction]:
        """:meth:`predict_run` of each run; every run is checked before any is predicted."""
        runs = list(runs)
        for run in runs:
            self.load_case_for(run)
            self._check_channels(run)
        return [self.predict_run(run) for run in runs]


def predictions_document(fitted: FittedModel, predictions: Sequence[RunPrediction], *,
                         series: bool = True, run_ids: Sequence[str] | None = None
                         ) -> dict[str, Any]:
    """The JSON answer of ``hitchfit predict --json`` and ``POST /fits/{id}/predictions``."""
    items = []
    for i, p in enumerate(predictions):
        d = p.to_dict(series=series)
        if run_ids is not None:
            d = {"run_id": run_ids[i], **d}
        items.append(d)
    return {
        "model": fitted.model.name,
        "model_options": fitted.report.model_options,
        "fitted_payloads_kg": fitted.fitted_payloads_kg,
        "across_payload": fitted.report.across_payload is not None,
        "window_s": None if fitted.window_s is None else list(fitted.window_s),
        "predictions": items,
    }
