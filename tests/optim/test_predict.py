"""Predictions from a fit's report (optim.predict), the lag's recursion (model.hitch.realization)
and the exports (optim.export), on real fits of synthetic braking runs."""

from __future__ import annotations

import copy
import csv
import io
import json

import numpy as np
import pytest

from model.hitch import MODELS, apply_response, get_model
from model.hitch.realization import KERNEL_TOLERANCE, discrete_filter
from optim.export import ExportError, export, export_csv, export_json, export_matlab, function_name
from optim.fit import FitOptions, fit_runs
from optim.predict import FittedModel, PredictionError, ReportError

FAST = dict(particles=12, iterations=15, restarts=1, seed=2, compare=(), cross_validate=False)


@pytest.fixture(scope="module")
def two_cases(braking_runs):
    return braking_runs(payloads_kg=(10000.0, 20000.0))


def _fit(runs, model, **kw):
    report = fit_runs(runs, FitOptions(model=model, **{**FAST, **kw}))
    # through JSON, as the CLI and the service read a report back
    return json.loads(json.dumps(report.to_dict()))


@pytest.fixture(scope="module")
def reports(two_cases):
    """model name -> report dict, fitted on two load cases with the thesis's 0..9 s window."""
    return {name: _fit(two_cases, name, window_s=(0.0, 9.0)) for name in sorted(MODELS)}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_predictions_of_the_fitted_runs_equal_the_reports_per_run_metrics(name, reports, two_cases):
    report = reports[name]
    fitted = FittedModel(report)
    preds = fitted.predict(two_cases)
    per_run = {p["name"]: p for lc in report["load_cases"] for p in lc["per_run"]}
    for run, p in zip(two_cases, preds, strict=True):
        assert p.fitted
        assert p.metrics.to_dict() == per_run[run.name]  # exactly, every field
        # the series cover the whole run; the scores only the window
        assert p.predicted_N.shape == (run.n_samples,)
        assert p.metrics.n_samples < run.n_samples
        assert p.load_case_payload_kg == run.payload_kg
        np.testing.assert_array_equal(p.residual_N, p.predicted_N - run.hitch_fx_N)


def test_a_single_fitted_run_alone_still_gets_the_reports_numbers(reports, two_cases):
    report = reports["lagged"]
    run = two_cases[4]
    (p,) = FittedModel(report).predict([run])
    expected = next(q for lc in report["load_cases"] for q in lc["per_run"] if q["name"] == run.name)
    assert p.metrics.to_dict() == expected


def test_a_new_run_of_a_fitted_payload_is_predicted_and_scored_with_weight_one(reports, braking_runs):
    new = braking_runs(payloads_kg=(20000.0,), speeds_kmh=(70.0,), seed=50)[0]
    new = new.replace(name="BR20070")
    report = reports["velocity"]
    (p,) = FittedModel(report).predict([new])
    assert not p.fitted
    assert p.metrics.weight == 1.0 and np.isfinite(p.metrics.nrmse_pct)
    lc = next(lc for lc in report["load_cases"] if lc["payload_kg"] == 20000.0)
    theta = np.array([lc["parameters"][n] for n in get_model("velocity").param_names])
    np.testing.assert_allclose(p.predicted_N, get_model("velocity").predict(theta[None], new)[0],
                               rtol=1e-12)


def test_a_run_with_the_same_name_but_other_bytes_is_not_taken_for_a_fitted_one(reports, two_cases):
    run = two_cases[0]
    other = run.replace(raw=run.raw.__class__(**{**run.raw.__dict__, "sha256": "0" * 64}))
    (p,) = FittedModel(reports["velocity"]).predict([other])
    assert not p.fitted


def test_a_run_without_measured_fxh_gets_a_prediction_and_no_scores(reports, two_cases):
    run = two_cases[1]
    (with_fx,) = FittedModel(reports["velocity"]).predict([run])
    (p,) = FittedModel(reports["velocity"]).predict([run.replace(hitch_fx_N=None)])
    assert p.metrics is None and p.residual_N is None
    np.testing.assert_array_equal(p.predicted_N, with_fx.predicted_N)
    d = p.to_dict()
    assert d["metrics"] is None and d["series"]["measured_N"] is None
    assert "no measured F_xh" in d["warnings"][0]


def test_a_payload_that_is_not_a_fitted_load_case_is_refused_listing_the_fitted_ones(reports, braking_runs):
    run = braking_runs(payloads_kg=(25000.0,), speeds_kmh=(80.0,))[0]
    with pytest.raises(PredictionError) as err:
        FittedModel(reports["velocity"]).predict([run])
    assert err.value.kind == "payload-not-fitted"
    assert "25000 kg" in str(err.value) and "10000 kg, 20000 kg" in str(err.value)
    assert err.value.details["fitted_payloads_kg"] == [10000.0, 20000.0]
    with pytest.raises(PredictionError, match="has no payload") as err:
        FittedModel(reports["velocity"]).predict([run.replace(payload_kg=None)])
    assert err.value.kind == "no-payload"


def test_a_missing_channel_is_named(reports, two_cases):
    run = two_cases[0].replace(hitch_fz_N=None)
    with pytest.raises(PredictionError, match="Fz_H") as err:
        FittedModel(reports["velocity"]).predict([run])
    assert err.value.kind == "missing-channel" and err.value.details["roles"] == ["hitch_fz"]


def test_reports_from_before_are_accepted_or_refused_naming_what_they_lack(reports, two_cases):
    report = reports["velocity"]
    old = copy.deepcopy(report)
    for key in ("model_options", "inputs", "input_sha256", "settings", "version", "software"):
        old.pop(key)
    (p,) = FittedModel(old).predict([two_cases[0]])
    # without the window in its settings the whole run is scored
    assert p.metrics.n_samples == two_cases[0].n_samples
    assert export_csv(old) == export_csv(report)

    for drop, named in (("load_cases", "'load_cases'"), ("model", "'model'")):
        bad = copy.deepcopy(report)
        bad.pop(drop)
        with pytest.raises(ReportError, match=named):
            FittedModel(bad)
    bad = copy.deepcopy(report)
    bad["load_cases"][1].pop("parameters")
    with pytest.raises(ReportError, match="load case 1 of the report lacks 'parameters'"):
        FittedModel(bad)
    # a report of another parametrisation (renamed coefficients) says so and what to do
    bad = copy.deepcopy(report)
    for lc in bad["load_cases"]:
        lc["parameters"]["A99"] = lc["parameters"].pop("A21")
    with pytest.raises(ReportError, match=r"A99.*now has A21.*fit the runs again"):
        FittedModel(bad)
    with pytest.raises(ReportError, match="not a JSON object"):
        FittedModel([1, 2])  # type: ignore[arg-type]


# -- the lag's recursion ---------------------------------------------------------------------

def test_the_realised_filter_reproduces_the_models_kernel_across_its_bounds(two_cases):
    model = get_model("lagged")
    lo, hi = model.nonlinear_bounds(two_cases)
    lo, hi = lo[: model.n_dynamic], hi[: model.n_dynamic]
    rng = np.random.default_rng(4)
    u = np.cumsum(rng.standard_normal((1, 900)), axis=1) * 1e4
    dt = two_cases[0].dt_s
    corners = [lo, hi, np.where([True, False], lo, hi), np.where([False, True], lo, hi)]
    for theta_dyn in corners + [lo + (hi - lo) * rng.random(lo.size) for _ in range(6)]:
        f = discrete_filter(model, theta_dyn, dt, u.shape[1])
        assert f.kernel_error <= KERNEL_TOLERANCE
        K = model.response_kernel(theta_dyn[None, :], dt, u.shape[1])
        expected = apply_response(u, K)[0]
        got = f.apply(u[0])
        assert np.max(np.abs(got - expected)) <= 1e-9 * np.max(np.abs(expected))
    assert discrete_filter(get_model("velocity"), np.zeros(0), dt, 10) is None


# -- exports ---------------------------------------------------------------------------------

def test_json_export_has_the_model_its_units_values_and_std_errors(reports):
    report = reports["velocity"]
    doc = export_json(report)
    model = get_model("velocity")
    assert doc["model"] == "velocity" and doc["equation"].startswith("F_xh = -A21 v - A22 a")
    assert [p["name"] for p in doc["parameters"]] == list(model.param_names)
    assert [p["unit"] for p in doc["parameters"]] == list(model.param_units)
    assert doc["inputs"]["Sbr"]["unit"] == "MPa" and "negative in braking" in doc["sign_conventions"]
    for lc, out in zip(report["load_cases"], doc["load_cases"], strict=True):
        assert out["values"] == lc["parameters"] and out["std_errors"] == lc["std_errors"]
        assert out["semitrailer_mass_kg"] == 8730.0 + lc["payload_kg"]
        assert out["filter"] is None
    assert json.loads(export(report, "json")) == doc


def test_json_export_of_a_lag_carries_each_load_cases_filter(reports):
    doc = export_json(reports["lagged"])
    for lc in doc["load_cases"]:
        f = lc["filter"]
        assert f["dt_s"] == pytest.approx(0.025) and f["kernel_error"] <= KERNEL_TOLERANCE
        assert len(f["A"]) == f["order"] == len(f["B"]) == len(f["C"])


def test_csv_export_has_one_row_per_load_case_and_a_column_per_parameter_and_error(reports):
    report = reports["two-mode"]
    rows = list(csv.DictReader(io.StringIO(export_csv(report))))
    names = get_model("two-mode").param_names
    assert len(rows) == 2
    for row, lc in zip(rows, report["load_cases"], strict=True):
        assert float(row["payload_kg"]) == lc["payload_kg"]
        for n in names:
            assert float(row[n]) == lc["parameters"][n]
            se = lc["std_errors"][n]
            assert (row[f"{n}_std_error"] == "") if se is None else float(row[f"{n}_std_error"]) == se


def test_matlab_export_writes_the_function_with_constant_coefficients(reports):
    text = export_matlab(reports["two-mode"])
    assert text.startswith("function Fxh = hitchfit_two_mode(v, a, x, Fzh, Sbr, m2)")
    assert function_name("two-mode") == "hitchfit_two_mode"
    assert "nearest" in text and "18730 kg (payload 10000 kg)" in text
    lc = reports["two-mode"]["load_cases"][1]
    assert repr(lc["parameters"]["C25_tow"]) in text


def test_matlab_export_refuses_what_it_cannot_write_and_a_lag_without_its_sample_interval(
        reports, two_cases):
    lt = _fit(two_cases[:3], "velocity", model_options={"fz_source": "load-transfer"})
    with pytest.raises(ExportError, match="load-transfer"):
        export_matlab(lt)
    assert export_json(lt)["model_options"]["fz_source"] == "load-transfer"
    old = copy.deepcopy(reports["lagged"])
    for i in old["inputs"]:
        i.pop("dt_s")
    with pytest.raises(ExportError, match=r"sample interval.*--dt"):
        export_matlab(old)
    assert export_matlab(old, dt_s=0.025).count("\n  case ") == 2
    with pytest.raises(ExportError, match="unknown export format 'xml'"):
        export(reports["velocity"], "xml")
