"""A fit's model exported for use outside hitchfit: JSON, CSV and a MATLAB function file.

- :func:`export_json`: the model, its equation, parameter names, units and descriptions, the
  values and standard errors of every load case, the input units and sign conventions, and for
  a model with output dynamics the discrete filter of each load case;
- :func:`export_csv`: one row per load case, one column per parameter and its standard error
  (and a row for the model across payloads, with a column per line intercept and slope);
- :func:`export_matlab`: one ``.m`` file defining ``Fxh = hitchfit_<model>(v, a, x, Fzh, Sbr,
  m2)`` with the coefficients as constants inside it. ``m2`` (semitrailer mass, kg) selects the
  load case whose semitrailer mass (tare + payload) is nearest, as a comment in the file says;
  a fit with a model across payloads evaluates its lines at ``m2`` instead.
  Static models work on vectors or sample by sample (a MATLAB Function block in Simulink); a
  model with output dynamics (``lagged``) runs the same recursion as hitchfit along the vectors
  of one run, from :func:`model.hitch.realization.discrete_filter` of the model's own kernel.

The MATLAB terms of each catalogue model are written here (:data:`_TERMS`); the Octave test runs
the file for every catalogue model and compares it with :class:`optim.predict.FittedModel`.
The dynamics come from the model class alone (its kernel), never from its parameter names.
"""

from __future__ import annotations

import csv
import io
import math
import re
import textwrap
from collections.abc import Mapping
from typing import Any

import numpy as np

from model.hitch import HitchModel, LaggedModel, LegacyModel, TwoModeModel, VelocityModel
from model.hitch.across_payload import line_names
from model.hitch.realization import DiscreteFilter, discrete_filter
from model.vehicle import semitrailer_mass_kg
from optim.predict import FittedModel, ReportError
from optim.result import LoadCaseFit

__all__ = [
    "EXPORT_FORMATS",
    "ExportError",
    "export",
    "export_csv",
    "export_json",
    "export_matlab",
    "function_name",
]

EXPORT_FORMATS = {
    "json": ("application/json", ".json"),
    "matlab": ("text/x-matlab; charset=utf-8", ".m"),
    "csv": ("text/csv; charset=utf-8", ".csv"),
}
"""Format -> (media type, file suffix)."""

EXPORT_VERSION = 1

INPUTS = {
    "v": ("m/s", "tractor speed"),
    "a": ("m/s^2", "tractor longitudinal acceleration (negative in braking)"),
    "x": ("m", "distance travelled since the run's first sample (trapezoid integral of v)"),
    "Fzh": ("N", "vertical hitch force F_zh (TruckSim Fz_H)"),
    "Sbr": ("MPa", "brake signal S_br (TruckSim Pbk_Con, brake control pressure)"),
    "m2": ("kg", "semitrailer mass, tare + payload: selects the coefficients"),
}

SIGN_CONVENTIONS = (
    "SI units; x forward, z up. F_xh is the force the tractor exerts on the semitrailer along x "
    "(TruckSim Fx_H): negative in braking, when the semitrailer pushes on the tractor. "
    "Coefficients can have either sign."
)


class ExportError(ReportError):
    """A report that cannot be exported in the format asked (named: what is missing, why)."""


def function_name(model_name: str) -> str:
    """``hitchfit_<model>`` with every character MATLAB does not allow in a name written ``_``."""
    return "hitchfit_" + re.sub(r"[^0-9A-Za-z_]", "_", model_name)


# -- the terms of each model -------------------------------------------------------------------

# Eq. 5 term by term: (sign, symbol in the equation, MATLAB expression of the regressor).
_EQ5 = (("-", "v", "v"), ("-", "a", "a"), ("+", "x", "x"), ("-", "F_zh", "Fzh"),
        ("-", "S_br", "Sbr"), ("-", "", "one"))


def _eq5_terms(model: HitchModel) -> tuple[tuple[str, str, str], ...]:
    if type(model) is VelocityModel:
        return _EQ5
    if type(model) is LegacyModel:
        return _EQ5[1:]
    raise ExportError(f"no MATLAB terms for model {model.name!r}")


def _static_of(model: HitchModel) -> HitchModel:
    return model.base if isinstance(model, LaggedModel) else model


def _columns(model: HitchModel) -> tuple[list[str], list[str], str]:
    """MATLAB lines computing ``X`` (the design columns), the linear parameter names in column
    order, and the static equation as text."""
    static = _static_of(model)
    lin = [p.name for p in model.parameters if p.linear]
    if type(static) in (VelocityModel, LegacyModel):
        terms = _eq5_terms(static)
        names = [p.name for p in static._linear_parameters()]
        cols = [f"{'-' if s == '-' else ''}{e}" for s, _, e in terms]
        eq = _eq5_text(terms, names)
        lines = [f"X = [{', '.join(cols)}];"]
    elif type(static) is TwoModeModel:
        terms = _EQ5
        base = ("A21", "A22", "A23", "B24", "C25", "O_ff")
        names = [f"{b}_brake" for b in base] + [f"{b}_tow" for b in base]
        cols = ", ".join(f"{'-' if s == '-' else ''}{e}" for s, _, e in terms)
        width = static.blend_width_mps2
        lines = [f"Xv = [{cols}];",
                 f"wb = 1 ./ (1 + exp(a ./ {_num(width)}));  % weight of the braking set",
                 "X = [wb .* Xv, (1 - wb) .* Xv];"]
        eq = (f"F_xh = w_b(a) ({_eq5_text(terms, names[:6])[7:]}) + (1 - w_b(a)) "
              f"({_eq5_text(terms, names[6:])[7:]}), w_b(a) = 1 / (1 + exp(a / {width:g} m/s^2))")
    else:
        raise ExportError(f"model {model.name!r} has no MATLAB export (hitchfit writes the terms "
                          "of velocity, legacy, two-mode and lagged); use the json export")
    if names != lin:
        raise ExportError(f"model {model.name!r} has linear parameters {', '.join(lin)}, not the "
                          f"{', '.join(names)} the MATLAB export writes")
    return lines, names, eq


def _eq5_text(terms, names) -> str:
    out = ""
    for (sign, sym, _), name in zip(terms, names, strict=True):
        term = f"{name} {sym}".strip()
        out += (f"{sign}{term}" if not out else f" {sign} {term}")
    return "F_xh = " + out


def equation(model: HitchModel) -> str:
    """The model's equation as text (``F_xh = ...``)."""
    if model.uses_load_transfer:
        suffix = "; F_zh from the load-transfer equations (thesis Eq. 1-2) with K2"
    else:
        suffix = ""
    try:
        eq = _columns(model)[2]
    except ExportError:
        eq = model.description
    if model.n_dynamic:
        eq = (f"F_xh = L[F_static], F_static: {eq.removeprefix('F_xh = ')}; L: {model.description}"
              " (discretised as hitchfit does; see 'filter')")
    return eq + suffix


# -- numbers and the sample interval -----------------------------------------------------------

def _num(x: float) -> str:
    """A float that reads back to the same double."""
    if not math.isfinite(x):
        return "NaN"
    return repr(float(x))


def _report_dt(fitted: FittedModel, dt_s: float | None) -> float | None:
    """The fit's sample interval: the one given, else the report's runs' (all equal)."""
    if dt_s is not None:
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ExportError(f"the sample interval must be a positive number of seconds, not {dt_s}")
        return float(dt_s)
    dts = {float(i["dt_s"]) for i in fitted.report.inputs if i.get("dt_s") is not None}
    if not dts:
        return None
    if max(dts) - min(dts) > 1e-9 * max(dts):
        raise ExportError(f"the fit's runs have different sample intervals "
                          f"({', '.join(f'{d:g}' for d in sorted(dts))} s); give the one to "
                          "export the filter at")
    return dts.pop()


def _filters(fitted: FittedModel, dt_s: float | None) -> list[DiscreteFilter | None]:
    """The filter of each load case, and last that of the model across payloads (if any)."""
    model = fitted.model
    cases = list(fitted.report.load_cases)
    thetas = [fitted.theta(lc) for lc in cases]
    if fitted.across_model is not None:
        # The lines share the nonlinear parameters: the base model's order of them is theirs.
        across = fitted.report.across_payload.fit
        base_at = fitted.across_model.coefficients_at(
            [across.parameters[n] for n in fitted.across_model.param_names], 0.0)
        thetas.append(np.array([base_at[n] for n in model.param_names]))
    if not model.n_dynamic:
        return [None] * len(thetas)
    dt = _report_dt(fitted, dt_s)
    if dt is None:
        raise ExportError(
            f"model {model.name!r} has output dynamics, whose discrete filter depends on the "
            "sample interval, and this report does not record its runs' sample interval (it was "
            "written before hitchfit recorded it): give it (CLI --dt, REST ?dt_s=)")
    n = max([int(i.get("n_samples") or 0) for i in fitted.report.inputs] + [1])
    out = []
    for theta in thetas:
        theta_dyn = theta[model.nonlinear_index][: model.n_dynamic]
        try:
            out.append(discrete_filter(model, theta_dyn, dt, n))
        except ValueError as exc:
            raise ExportError(str(exc)) from None
    return out


def _m2(fitted: FittedModel, lc: LoadCaseFit) -> float | None:
    if lc.payload_kg is None:
        return None
    return semitrailer_mass_kg(lc.payload_kg, fitted.model.trailer_tare_kg)


# -- the formats -------------------------------------------------------------------------------

def _filter_dict(f: DiscreteFilter | None) -> dict[str, Any] | None:
    if f is None:
        return None
    return {"form": "w[k] = u[k] - u[0]; y[k] = u[0] + C s[k] + D w[k]; s[k+1] = A s[k] + B w[k]; "
                    "s[0] = 0 (u: the static prediction, y: F_xh)",
            "dt_s": f.dt_s, "order": f.order, "A": f.A.tolist(), "B": f.B.tolist(),
            "C": f.C.tolist(), "D": f.D, "kernel_error": f.kernel_error}


def export_json(report: Mapping[str, Any], *, dt_s: float | None = None) -> dict[str, Any]:
    """The fitted model as a JSON-safe dict (see the module docstring).

    Raises
    ------
    ReportError
        The report lacks what the model needs (see :class:`optim.predict.FittedModel`).
    ExportError
        A model with dynamics whose sample interval is unknown.
    """
    from model.jsonsafe import json_safe

    fitted = FittedModel(report)
    model = fitted.model
    filters = _filters(fitted, dt_s)
    across = None
    ap = fitted.report.across_payload
    if ap is not None:
        lines = fitted.across_model
        across = {
            "form": "theta(m2) = theta_0 + theta_m2 * m2 for every linear coefficient theta; the "
                    "nonlinear parameters are shared",
            "payloads_kg": ap.payloads_kg,
            "semitrailer_masses_kg": ap.semitrailer_masses_kg,
            "runs": ap.fit.runs,
            "parameters": [{"name": p.name, "unit": p.unit, "description": p.description,
                            "linear": p.linear} for p in lines.parameters],
            "values": {n: ap.fit.parameters[n] for n in lines.param_names},
            "std_errors": {n: ap.fit.std_errors.get(n) for n in lines.param_names},
            "cost_rms_N": ap.fit.cost_rms_N,
            "filter": _filter_dict(filters[-1]),
        }
    return json_safe({
        "format": "hitchfit-model",
        "export_version": EXPORT_VERSION,
        "hitchfit_version": fitted.report.version,
        "model": model.name,
        "model_options": model.options(),
        "description": model.description,
        "equation": equation(model),
        "parameters": [{"name": p.name, "unit": p.unit, "description": p.description,
                        "linear": p.linear} for p in model.parameters],
        "inputs": {k: {"unit": u, "description": d} for k, (u, d) in INPUTS.items()},
        "output": {"name": "Fxh", "unit": "N", "description": "longitudinal hitch force F_xh"},
        "sign_conventions": SIGN_CONVENTIONS,
        "semitrailer_tare_kg": model.trailer_tare_kg,
        "load_cases": [{
            "payload_kg": lc.payload_kg,
            "semitrailer_mass_kg": _m2(fitted, lc),
            "runs": lc.runs,
            "values": {n: lc.parameters[n] for n in model.param_names},
            "std_errors": {n: lc.std_errors.get(n) for n in model.param_names},
            "cost_rms_N": lc.cost_rms_N,
            "filter": _filter_dict(f),
        } for lc, f in zip(fitted.report.load_cases, filters[:len(fitted.report.load_cases)],
                           strict=True)],
        "across_payload": across,
        "selection": ("across payloads: the lines evaluated at m2" if across is not None else
                      "per load case: the load case whose semitrailer mass is nearest m2"),
    })


def export_csv(report: Mapping[str, Any]) -> str:
    """One row per load case: payload, semitrailer mass, each parameter and its standard error."""
    fitted = FittedModel(report)
    names = fitted.model.param_names
    lines = () if fitted.across_model is None else tuple(
        n for n in fitted.across_model.param_names if n not in names)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["model", "kind", "payload_kg", "semitrailer_mass_kg",
                *[c for n in (*names, *lines) for c in (n, f"{n}_std_error")]])

    def cells(lc: LoadCaseFit, which) -> list[str]:
        out = []
        for n in which:
            if n not in lc.parameters:
                out += ["", ""]
                continue
            se = lc.std_errors.get(n)
            out += [_num(lc.parameters[n]), "" if se is None else _num(se)]
        return out

    for lc in fitted.report.load_cases:
        m2 = _m2(fitted, lc)
        w.writerow([fitted.model.name, "load-case",
                    "" if lc.payload_kg is None else _num(lc.payload_kg),
                    "" if m2 is None else _num(m2), *cells(lc, names), *[""] * (2 * len(lines))])
    if fitted.report.across_payload is not None:
        w.writerow([fitted.model.name, "across-payload", "", "",
                    *cells(fitted.report.across_payload.fit, (*names, *lines))])
    return buf.getvalue()


def _matlab_matrix(rows: list[list[float]]) -> str:
    return "[" + "; ...\n     ".join(" ".join(_num(x) for x in r) for r in rows) + "]"


def export_matlab(report: Mapping[str, Any], *, dt_s: float | None = None) -> str:
    """The ``.m`` function file of the fitted model (see the module docstring).

    Raises
    ------
    ExportError
        A model without MATLAB terms, a load-transfer F_zh (the function takes F_zh as an input),
        or a model with dynamics whose sample interval is unknown.
    """
    fitted = FittedModel(report)
    model = fitted.model
    if model.uses_load_transfer:
        raise ExportError(
            f"the fit's model computes F_zh from the load-transfer equations (fz_source "
            f"'{model.fz_source}'), which the MATLAB export does not write: the exported function "
            "takes the measured F_zh as its input Fzh; use the json export, or fit with the "
            "measured F_zh")
    lines, lin_names, static_eq = _columns(model)
    filters = _filters(fitted, dt_s)
    fname = function_name(model.name)
    cases = fitted.report.load_cases
    m2s = [_m2(fitted, lc) for lc in cases]
    lin_idx = [model.param_names.index(n) for n in lin_names]
    P = [[float(fitted.theta(lc)[i]) for i in lin_idx] for lc in cases]
    ap = fitted.report.across_payload

    doc = [
        f"function Fxh = {fname}(v, a, x, Fzh, Sbr, m2)",
        f"%{fname.upper()}  Longitudinal hitch force F_xh (N) of a hitchfit fit of model "
        f"'{model.name}'.",
        f"%   Fxh = {fname}(v, a, x, Fzh, Sbr, m2)",
        "%",
        f"%   {static_eq}",
    ]
    if model.n_dynamic:
        doc += ["%   passed through the model's output dynamics, run as the discrete filter of",
                "%   hitchfit (the same recursion along the vectors, from rest in steady state at the",
                "%   first sample; the filter of each load case is below). Pass the whole run as",
                f"%   vectors sampled every {filters[0].dt_s:.6g} s, the fit's sample interval: the "
                "filter",
                "%   is valid for that interval only."]
    else:
        doc += ["%   Vectors of one run, or scalars sample by sample (e.g. in a MATLAB Function",
                "%   block in Simulink)."]
    doc += ["%", "%   Inputs (SI):"]
    doc += [f"%     {k:<4} {u:<6} {d}" for k, (u, d) in INPUTS.items()]
    doc += ["%   Output:", "%     Fxh  N      longitudinal hitch force on the semitrailer",
            *[f"%   {line}" for line in textwrap.wrap(SIGN_CONVENTIONS, 88)], "%"]
    if ap is not None:
        doc += ["%   One model across payloads: every coefficient is a line in the semitrailer mass,",
                "%   p(m2) = P0 + Pm2 * m2, fitted over the payloads (semitrailer masses)",
                *[f"%     {p:g} kg ({m:.0f} kg)" for p, m in zip(ap.payloads_kg,
                                                             ap.semitrailer_masses_kg, strict=True)],
                "%   Outside that range the lines are extrapolated."]
    elif len(cases) == 1 and m2s[0] is None:
        doc += ["%   One coefficient set (the fit grouped all runs); m2 is not used."]
    else:
        doc += ["%   Coefficients per load case (semitrailer mass = tare "
                f"{_num(model.trailer_tare_kg)} kg + payload):"]
        doc += [f"%     {m:.0f} kg (payload {lc.payload_kg:g} kg)" for m, lc in zip(m2s, cases, strict=True)]
        doc += ["%   This is a per-load-case fit: m2 selects the load case whose semitrailer mass is",
                "%   nearest (no interpolation between load cases)."]
    doc += [f"%   Generated by hitchfit {fitted.report.version or ''} from its fit report; "
            f"parameters {', '.join(lin_names)}."]

    if ap is not None:
        p0 = [ap.fit.parameters[line_names(n)[0]] for n in lin_names]
        pm2 = [ap.fit.parameters[line_names(n)[1]] for n in lin_names]
        body = [
            "",
            f"% the lines of {' '.join(lin_names)}: p(m2) = P0 + Pm2 * m2",
            f"P0 = {_matlab_matrix([p0])};",
            f"Pm2 = {_matlab_matrix([pm2])};",
            "p = P0 + Pm2 * m2;",
            "k = 1;",
        ]
        filters = filters[-1:]
    else:
        body = [
            "",
            f"M2 = [{' '.join(_num(m) for m in m2s if m is not None)}];  % semitrailer mass of each load case (kg)",
            f"% one row per load case: {' '.join(lin_names)}",
            f"P = {_matlab_matrix(P)};",
        ]
        if len(cases) == 1:
            body.append("k = 1;")
        else:
            body.append("[~, k] = min(abs(M2 - m2));  % the nearest load case")
        body.append("p = P(k, :);")
    body += [
        "n = numel(v);",
        "if numel(a) ~= n || numel(x) ~= n || numel(Fzh) ~= n || numel(Sbr) ~= n",
        f"  error('{fname}: v, a, x, Fzh and Sbr must have the same number of samples');",
        "end",
        "shape = size(v);",
        "v = v(:); a = a(:); x = x(:); Fzh = Fzh(:); Sbr = Sbr(:);",
        "one = ones(n, 1);",
        *lines,
        "u = X * p.';",
    ]
    if model.n_dynamic:
        body.append("% the discrete filter of each load case: s(k+1) = A s(k) + B w(k), "
                    "y(k) = C s(k) + D w(k)")
        body.append("switch k")
        for i, f in enumerate(filters, start=1):
            r = f.order
            A = _matlab_matrix(f.A.tolist()) if r else "zeros(0, 0)"
            B = "[" + "; ".join(_num(b) for b in f.B) + "]" if r else "zeros(0, 1)"
            C = "[" + " ".join(_num(c) for c in f.C) + "]" if r else "zeros(1, 0)"
            body += [f"  case {i}",
                     f"    A = {A};", f"    B = {B};", f"    C = {C};", f"    D = {_num(f.D)};"]
        body += [
            "end",
            "w = u - u(1);",
            "s = zeros(size(A, 1), 1);",
            "y = zeros(n, 1);",
            "for i = 1:n",
            "  y(i) = C * s + D * w(i);",
            "  s = A * s + B * w(i);",
            "end",
            "Fxh = reshape(u(1) + y, shape);",
        ]
    else:
        body.append("Fxh = reshape(u, shape);")
    body.append("end")
    return "\n".join(doc + body) + "\n"


def export(report: Mapping[str, Any], fmt: str, *, dt_s: float | None = None) -> str:
    """The export of ``report`` in ``fmt`` (a key of :data:`EXPORT_FORMATS`) as text."""
    import json

    if fmt == "json":
        return json.dumps(export_json(report, dt_s=dt_s), indent=2) + "\n"
    if fmt == "csv":
        return export_csv(report)
    if fmt == "matlab":
        return export_matlab(report, dt_s=dt_s)
    raise ExportError(f"unknown export format {fmt!r}; formats: {', '.join(EXPORT_FORMATS)}")
