"""Model choice by held-out error: paired differences, their standard errors, the verdicts."""

from __future__ import annotations

import pytest

from model.hitch import get_model
from optim.choice import model_choice
from optim.fit import FitOptions, FitReport, fit_runs
from optim.report import render_markdown

FOLDS = [f"f{i}" for i in range(6)]


def _folds(values):
    return list(zip(FOLDS, values, strict=True))


def test_an_extra_parameter_that_does_not_lower_the_held_out_error_does_not_pay():
    mc = model_choice({"small": _folds([10, 11, 12, 10, 11, 12]),
                       "big": _folds([10.1, 10.8, 12.2, 9.9, 11.1, 11.9])},
                      {"small": 6, "big": 8})
    (pair,) = mc["pairs"]
    assert pair["model"] == "big" and pair["against"] == "small" and pair["extra_params"] == 2
    d = [0.1, -0.2, 0.2, -0.1, 0.1, -0.1]
    assert pair["mean_difference_N"] == pytest.approx(sum(d) / 6)
    mean = sum(d) / 6
    se = (sum((x - mean) ** 2 for x in d) / 5 / 6) ** 0.5
    assert pair["std_error_N"] == pytest.approx(se)
    assert "do not pay for themselves" in pair["verdict"]
    assert mc["preferred"] == "small" and "prefer small" in mc["statement"]


def test_a_consistently_better_bigger_model_is_preferred_and_ranked_first():
    mc = model_choice({"small": _folds([10, 11, 12, 10, 11, 12]),
                       "big": _folds([9, 10.1, 11, 9.2, 10, 11.1]),
                       "worse": _folds([20, 21, 22, 20, 21, 22])},
                      {"small": 6, "big": 8, "worse": 12})
    assert [r["model"] for r in mc["ranking"]] == ["big", "small", "worse"]
    assert mc["preferred"] == "big"
    verdicts = {(p["model"], p["against"]): p["verdict"] for p in mc["pairs"]}
    assert "pay for themselves" in verdicts[("big", "small")]
    assert "overfit" in verdicts[("worse", "big")]
    assert model_choice({"only": _folds([1, 2, 3, 4, 5, 6])}, {"only": 1}) is None


def test_the_report_says_which_model_the_held_out_data_prefer(load_case_runs, made_by):
    """Data made by the velocity model with noise: the lag's two extra parameters cannot pay for
    themselves on held-out speeds, and the report says so."""
    velocity = get_model("velocity")
    theta = [150.0, 21000.0, 0.2, 0.3, 8000.0, -40000.0]
    runs = made_by(velocity, theta, load_case_runs, noise_N=300.0, seed=4)
    rep = fit_runs(runs, FitOptions(model="lagged", compare=("velocity",), particles=16,
                                    iterations=30, restarts=2))
    mc = rep.model_choice
    assert {r["model"] for r in mc["ranking"]} == {"lagged", "velocity"}
    assert all(r["folds"] == 3 for r in mc["ranking"])
    (pair,) = mc["pairs"]
    assert pair["model"] == "lagged" and pair["extra_params"] == 2 and pair["n_folds"] == 3
    assert mc["preferred"] == "velocity"
    # the lagged folds are the report's cross-validation folds
    cv = {f.held_out: f.rmse_N for f in rep.load_cases[0].cross_validation}
    lagged = next(r for r in mc["ranking"] if r["model"] == "lagged")
    assert lagged["mean_held_out_rmse_N"] == pytest.approx(sum(cv.values()) / 3)
    again = FitReport.from_dict(rep.to_dict())
    assert again.model_choice == rep.to_dict()["model_choice"]
    md = render_markdown(again)
    assert "## Model choice on held-out data" in md and "prefer velocity" in md
    # without cross-validation there is no choice to report
    assert fit_runs(runs[:2], FitOptions(compare=("legacy",), cross_validate=False,
                                         particles=8, iterations=5, restarts=1)).model_choice is None
