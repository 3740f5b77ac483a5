"""One model across payloads: fitted jointly, validated leave-one-payload-out, predicting
payloads that were not fitted (reference runs at 10/20/30 t fitted, 15/25 t predicted)."""

from __future__ import annotations

import numpy as np
import pytest

from model.reference import simulate_braking
from model.run import build_run
from optim.fit import FitOptions, fit_runs
from optim.options import FitRequestError
from optim.predict import FittedModel
from optim.result import FitReport

SPEEDS = (60.0, 80.0, 100.0)
QUICK = {"particles": 20, "iterations": 60, "restarts": 2, "seed": 5}

NRMSE_FACTOR = 2.0
"""How far above the worst per-load-case NRMSE at the neighbouring fitted payloads a prediction
of the model across payloads at a payload between them may be. Measured on these runs (seed 5):
15 t 9.2-11.3 % against at most 8.2 % at 10 and 20 t (ratio 1.37), 25 t 7.2-8.9 % against at
most 8.2 % at 20 and 30 t (ratio 1.08)."""


def _runs(payloads):
    return [build_run(r) for r in simulate_braking([(p, v) for p in payloads for v in SPEEDS],
                                                   interval_s=0.05)]


@pytest.fixture(scope="module")
def fitted():
    runs = _runs((10000.0, 20000.0, 30000.0))
    report = fit_runs(runs, FitOptions(payload_model="linear", compare=(), **QUICK))
    return runs, report


def test_the_joint_fit_reaches_the_least_squares_optimum_and_round_trips(fitted):
    _, report = fitted
    across = report.across_payload
    assert across is not None
    assert len(report.load_cases) == 3  # the per-load-case fits are there too
    fit = across.fit
    assert fit.payload_kg is None and len(fit.runs) == 9
    assert set(fit.parameters) == {f"{n}{s}" for n in ("A21", "A22", "A23", "B24", "C25", "O_ff")
                                   for s in ("_0", "_m2")}
    assert fit.cost_rms_N == pytest.approx(fit.oracle_cost_rms_N, rel=1e-6)
    assert all(v is not None for v in fit.std_errors.values())
    assert across.payloads_kg == [10000.0, 20000.0, 30000.0]
    assert [round(m) for m in across.semitrailer_masses_kg] == [18730, 28730, 38730]
    again = FitReport.from_dict(report.to_dict())
    assert again.across_payload.fit.parameters == fit.parameters
    assert again.across_payload.comparison == across.comparison


def test_leave_one_payload_out_and_its_comparison_with_the_load_cases(fitted):
    _, report = fitted
    across = report.across_payload
    folds = across.leave_one_payload_out
    assert [f.payload_kg for f in folds] == [10000.0, 20000.0, 30000.0]
    for fold in folds:
        assert len(fold.per_run) == 3 and np.isfinite(fold.nrmse_pct)
        # fitted without the payload it is scored on: worse than the joint fit on it
        lc = report.load_case(fold.payload_kg)
        assert {p.name for p in fold.per_run} == set(lc.runs)
    rows = {c["payload_kg"]: c for c in across.comparison}
    assert set(rows) == {10000.0, 20000.0, 30000.0}
    for payload, row in rows.items():
        fold = next(f for f in folds if f.payload_kg == payload)
        assert row["leave_one_payload_out_nrmse_pct"] == fold.nrmse_pct
        assert row["per_load_case_cv_nrmse_pct"] is not None
        # one line per coefficient cannot fit a payload better than its own coefficients
        assert row["across_payload_nrmse_pct"] >= row["per_load_case_nrmse_pct"] * (1 - 1e-9)
    # Two payloads determine a line through poorly identified coefficient sets: the folds are
    # far worse than the per-load-case cross-validation, and the report says so.
    assert any("leave-one-payload-out" in w and "fit more payloads" in w
               for w in across.warnings)


def test_payloads_between_the_fitted_ones_are_predicted_by_the_lines(fitted):
    runs, report = fitted
    model = FittedModel(report.to_dict())
    new = _runs((15000.0, 25000.0))
    preds = model.predict(new)
    per_load_case = {lc.payload_kg: [p.nrmse_pct for p in lc.per_run] for lc in report.load_cases}
    for pred in preds:
        assert pred.predicted_by == "across-payload" and pred.load_case_payload_kg is None
        assert pred.fitted is False
        assert any("not a fitted load case" in w for w in pred.warnings)
        assert not any("extrapolated" in w for w in pred.warnings)
        below, above = pred.payload_kg - 5000.0, pred.payload_kg + 5000.0
        neighbours = max(per_load_case[below] + per_load_case[above])
        assert pred.metrics.nrmse_pct <= NRMSE_FACTOR * neighbours, (pred.name, neighbours)
        # the coefficients used are the lines at the run's semitrailer mass
        p = report.across_payload.fit.parameters
        m2 = pred.semitrailer_mass_kg
        assert pred.parameters["A22"] == pytest.approx(p["A22_0"] + p["A22_m2"] * m2)
    # a fitted payload keeps its own load case
    own = model.predict_run(runs[4])
    assert own.predicted_by == "load-case" and own.load_case_payload_kg == 20000.0


def test_a_payload_outside_the_fitted_range_is_predicted_with_a_warning(fitted):
    _, report = fitted
    (pred,) = FittedModel(report.to_dict()).predict(_runs((40000.0,))[:1])
    assert pred.predicted_by == "across-payload"
    assert any("outside the fitted payloads 10000-30000 kg" in w and "extrapolated" in w
               for w in pred.warnings)


def test_two_payloads_fit_lines_but_skip_the_folds_saying_why():
    runs = _runs((10000.0, 30000.0))
    report = fit_runs(runs, FitOptions(payload_model="linear", compare=(), **QUICK))
    assert report.across_payload.leave_one_payload_out == []
    assert any("leave-one-payload-out skipped: 2 payloads" in w
               for w in report.across_payload.warnings)


@pytest.mark.parametrize(("options", "message"), [
    ({"payload_model": "quadratic"}, "unknown payload_model 'quadratic'"),
    ({"payload_model": "linear", "single_group": True}, "cannot be combined with single_group"),
])
def test_bad_payload_model_requests_name_the_field(options, message):
    with pytest.raises(FitRequestError, match=message) as err:
        fit_runs(_runs((10000.0, 20000.0))[:2], FitOptions(**options, **QUICK))
    assert err.value.field == "payload_model"


def test_one_payload_cannot_make_a_line():
    with pytest.raises(FitRequestError, match="at least two payloads .* 10000 kg") as err:
        fit_runs(_runs((10000.0,)), FitOptions(payload_model="linear", **QUICK))
    assert err.value.field == "payload_model"
