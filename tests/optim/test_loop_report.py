"""Closed-loop metrics in every report, the output-error fit, and predictions in the loop.

Small data while the loop is slow: reference runs at 0.05 s, two speeds per load case, short
swarms.
"""

from __future__ import annotations

import csv
import io
import math

import numpy as np
import pytest

from model.closed_loop import prepare_loop, simulate_loop
from model.hitch import get_model
from model.hitch.velocity import VelocityModel
from model.reference import simulate_braking
from model.run import build_run
from optim.closed_loop_metrics import evaluate_closed_loop
from optim.fit import FitOptions, fit_runs, plan_fit
from optim.objective import ParameterLayout
from optim.options import FitRequestError, RunMeta, check
from optim.output_error import LoopCost
from optim.plots import closed_loop_plot_name, plot_data
from optim.predict import FittedModel
from optim.report import closed_loop_text, per_run_csv, render_markdown
from optim.result import FitReport

QUICK = {"particles": 12, "iterations": 15, "restarts": 1, "cross_validate": False}
LOOP_KEYS = {"fx_nrmse_pct", "speed_rmse_mps", "stop_distance_error_m", "stable"}


@pytest.fixture(scope="module")
def runs():
    cases = [(10000.0, 60.0), (10000.0, 100.0), (30000.0, 60.0), (30000.0, 100.0)]
    return [build_run(r) for r in simulate_braking(cases, interval_s=0.05)]


@pytest.fixture(scope="module")
def one_case(runs):
    return [r for r in runs if r.payload_kg == 10000.0]


@pytest.fixture(scope="module")
def report(runs):
    return fit_runs(runs, FitOptions(compare=("legacy",), **QUICK))


def _loop_cost(model, theta, runs, speed_weight=0.0):
    """The closed-loop cost computed here, independently of optim.output_error: RMS over every
    sample of every run of (F_loop - F_meas), plus the speed term."""
    res = simulate_loop(prepare_loop(runs, model), model, np.atleast_2d(theta))
    if not res.stable.all():
        return math.inf
    sq, n = 0.0, 0
    for i, run in enumerate(runs):
        k = run.n_samples
        sq += float(np.sum((res.hitch_fx_N[0, i, :k] - run.hitch_fx_N) ** 2))
        sq += speed_weight**2 * float(np.sum((res.speed_mps[0, i, :k] - run.speed_mps) ** 2))
        n += k
    return math.sqrt(sq / n)


def _theta(model, params):
    return np.array([params[n] for n in model.param_names])


def test_every_load_case_and_model_has_closed_loop_metrics(report, runs):
    assert len(report.load_cases) == 2
    for lc, comp in zip(report.load_cases, report.comparison, strict=True):
        assert lc.closed_loop["available"] and lc.closed_loop["mode"] == "tyre-forces"
        sm = lc.closed_loop["summary"]
        assert sm["runs"] == sm["stable"] == len(lc.runs) and sm["without_inputs"] == 0
        for p in lc.per_run:
            assert set(p.closed_loop) == LOOP_KEYS and p.closed_loop["stable"]
            assert p.closed_loop["fx_nrmse_pct"] > 0 and p.closed_loop["speed_rmse_mps"] > 0
        assert sm["fx_nrmse_pct_max"] == max(p.closed_loop["fx_nrmse_pct"] for p in lc.per_run)
        assert set(comp.closed_loop) == {"velocity", "legacy"}
        for name, d in comp.closed_loop.items():
            assert d["available"] and set(d["per_run"]) == set(lc.runs), name
        # the primary's entry is the load case's own
        assert comp.closed_loop["velocity"]["per_run"] == {p.name: p.closed_loop
                                                          for p in lc.per_run}
        # the loop of the reported coefficients, run again here on runs read again (so not
        # the remembered loop), scores the same
        model = get_model("velocity")
        members = [build_run(r.raw) for r in runs if r.name in lc.runs]
        again = evaluate_closed_loop(model, _theta(model, lc.parameters), members)
        assert again.per_run == {p.name: p.closed_loop for p in lc.per_run}
        assert lc.timings["closed_loop"] > 0
    assert report.timings["closed_loop"] > 0
    back = FitReport.from_dict(report.to_dict())
    assert back.load_cases[0].closed_loop == report.load_cases[0].closed_loop
    assert back.load_cases[0].per_run[0].closed_loop == report.load_cases[0].per_run[0].closed_loop
    assert back.comparison[1].closed_loop == report.comparison[1].closed_loop


def test_the_report_shows_and_plots_the_closed_loop(report, runs):
    md = render_markdown(report)
    assert md.count("### Closed loop") == 2 and "stop distance error (m)" in md
    text = closed_loop_text(report)
    assert text.count("closed loop ") == 2 and "stable 2/2 runs" in text
    data = plot_data(report, runs)
    for payload in (10000.0, 30000.0):
        name = closed_loop_plot_name(payload)
        assert name in data.names and data.kind(name) == "closed_loop"


def test_a_run_without_tyre_forces_gets_null_and_a_warning(one_case):
    bare = one_case[0].replace(tyre_fx_N=None)
    rep = fit_runs([bare, one_case[1]], FitOptions(compare=(), **QUICK))
    lc = rep.load_cases[0]
    by_name = lc.per_run_by_name()
    assert by_name[bare.name].closed_loop is None
    assert by_name[one_case[1].name].closed_loop["stable"]
    assert set(lc.closed_loop["without_inputs"]) == {bare.name}
    assert lc.closed_loop["summary"]["without_inputs"] == 1
    assert lc.closed_loop["summary"]["runs"] == 1
    notes = [w for w in rep.warnings if "no closed loop" in w]
    assert len(notes) == 1 and bare.name in notes[0] and "tyre_fx" in notes[0]
    assert rep.to_dict()["load_cases"][0]["per_run"][0]["closed_loop"] is None


def test_no_run_with_tyre_forces_still_fits(one_case):
    bare = [r.replace(tyre_fx_N=None) for r in one_case]
    rep = fit_runs(bare, FitOptions(compare=(), objective="output-error", **QUICK))
    lc = rep.load_cases[0]
    assert lc.closed_loop["available"] is False
    assert "no run has the closed loop's inputs" in lc.closed_loop["reason"]
    assert lc.output_error == {"available": False, "reason": lc.closed_loop["reason"]}
    assert any("output-error fit not possible" in w for w in lc.warnings)
    assert all(p.closed_loop is None for p in lc.per_run)


def test_lagged_runs_in_the_loop_like_every_model(one_case):
    rep = fit_runs(one_case, FitOptions(model="lagged", compare=(), particles=8, iterations=4,
                                        restarts=1, cross_validate=False))
    lc = rep.load_cases[0]
    assert lc.closed_loop["available"] is True
    for p in lc.per_run:
        assert set(p.closed_loop) >= LOOP_KEYS and math.isfinite(p.closed_loop["fx_nrmse_pct"])


class _NoLoopForm(VelocityModel):
    """A model whose force the loop cannot take (no catalogue model is one)."""

    def loop_form(self):
        return None


def test_a_model_the_loop_refuses_is_not_available_not_an_error(one_case):
    model = _NoLoopForm()
    theta = np.ones(model.n_params)
    ev = evaluate_closed_loop(model, theta, one_case)
    assert ev.available is False and "static nonlinear parameters" in ev.reason
    assert all(v is None for v in ev.per_run.values())


def test_closed_loop_off(one_case, runs):
    rep = fit_runs(one_case, FitOptions(compare=("legacy",), closed_loop=False, **QUICK))
    lc = rep.load_cases[0]
    assert lc.closed_loop is None and all(p.closed_loop is None for p in lc.per_run)
    assert rep.comparison[0].closed_loop == {}
    assert "closed_loop" not in lc.timings
    assert closed_loop_plot_name(10000.0) not in plot_data(rep, runs).names
    assert rep.settings["closed_loop"] is False


def test_output_error_is_never_worse_in_the_loop_and_its_costs_are_the_loops(one_case):
    rep = fit_runs(one_case, FitOptions(compare=(), objective="output-error", **QUICK))
    lc = rep.load_cases[0]
    oe = lc.output_error
    model = get_model("velocity")
    ee = _theta(model, oe["equation_error_parameters"])
    fitted = _theta(model, lc.parameters)
    assert oe["available"] and oe["cost_output_error"] <= oe["cost_equation_error"]
    # both costs are what the loop gives for those coefficients, computed independently
    assert oe["cost_equation_error"] == pytest.approx(_loop_cost(model, ee, one_case), rel=1e-9)
    assert oe["cost_output_error"] == pytest.approx(_loop_cost(model, fitted, one_case), rel=1e-9)
    assert oe["improved"] == (not np.array_equal(fitted, ee))
    assert oe["iterations"] == len(oe["history"]) <= QUICK["iterations"]
    assert oe["evaluations"] == oe["iterations"] * QUICK["particles"] + 2
    assert sum(oe["rejected"].values()) <= oe["evaluations"]
    # the open-loop cost reported is the reported coefficients', the equation-error one is kept
    assert oe["equation_error_cost_rms_N"] <= lc.cost_rms_N + 1e-9
    assert lc.timings["output_error"] > 0
    assert rep.settings["objective"] == "output-error"


def test_a_swarm_that_cannot_beat_the_seed_keeps_the_equation_error_coefficients(one_case):
    # one iteration: the best is the seed (the equation-error optimum) or a particle that beat it
    rep = fit_runs(one_case, FitOptions(compare=(), objective="output-error", particles=2,
                                        iterations=1, restarts=1, cross_validate=False))
    lc = rep.load_cases[0]
    oe = lc.output_error
    assert oe["cost_output_error"] <= oe["cost_equation_error"]
    if not oe["improved"]:
        assert lc.parameters == oe["equation_error_parameters"]
        assert any("did not beat" in w for w in lc.warnings)


def test_the_speed_weight_enters_the_cost(one_case):
    model = get_model("velocity")
    layout = ParameterLayout.build(model)
    plan = fit_runs(one_case, FitOptions(compare=(), **QUICK)).load_cases[0]
    theta = _theta(model, plan.parameters)
    inputs = prepare_loop(one_case, model)
    for w in (0.0, 3000.0):
        cost = LoopCost(model, layout, inputs, one_case, speed_weight=w)(theta[None, :])[0]
        assert cost == pytest.approx(_loop_cost(model, theta, one_case, w), rel=1e-9)


def test_unstable_particles_are_rejected_and_counted(one_case):
    model = get_model("velocity")
    layout = ParameterLayout.build(model)
    good = _theta(model, fit_runs(one_case, FitOptions(compare=(), **QUICK))
                  .load_cases[0].parameters)
    unstable = good.copy()
    unstable[model.param_names.index("A23")] = -2e6  # the loop diverges (see test_closed_loop)
    cost_fn = LoopCost(model, layout, prepare_loop(one_case, model), one_case)
    costs = cost_fn(np.stack([good, unstable, unstable]))
    assert np.isfinite(costs[0]) and np.all(np.isinf(costs[1:]))
    assert sum(cost_fn.rejected.values()) == 2 and cost_fn.evaluations == 3
    res = simulate_loop(prepare_loop(one_case, model), model, unstable[None, :])
    first = int(np.nanargmin(res.unstable_at_s[0]))
    assert dict(cost_fn.rejected) == {res.reason_text(0, first): 2}


def test_bad_objective_and_loop_options_are_refused_naming_the_field(one_case):
    metas = [RunMeta.of_run(r) for r in one_case]
    for kw, field in (({"objective": "closed"}, "objective"),
                      ({"loop_mode": "brake-pedal"}, "loop_mode"),
                      ({"output_error_speed_weight": -1.0}, "output_error_speed_weight"),
                      ({"objective": "output-error", "closed_loop": False}, "closed_loop")):
        with pytest.raises(FitRequestError) as exc:
            check(FitOptions(**kw), metas)
        assert exc.value.field == field
        if field == "objective":
            assert "equation-error or output-error" in str(exc.value)
    assert FitOptions.from_dict(FitOptions(objective="output-error").to_dict()).objective == \
        "output-error"
    plan_fit(one_case, FitOptions(objective="output-error"))


def test_predictions_carry_the_reports_closed_loop(report, runs):
    fitted = FittedModel.from_report(report.to_dict())
    preds = fitted.predict(runs)
    for p in preds:
        lc = report.load_case(p.payload_kg)
        assert p.closed_loop == lc.per_run_by_name()[p.name].closed_loop
        assert p.to_dict(series=False)["closed_loop"] == p.closed_loop
    bare = fitted.predict([runs[0].replace(tyre_fx_N=None)])[0]
    assert bare.closed_loop is None
    assert any("no closed-loop scores" in w and "tyre_fx" in w for w in bare.warnings)


def test_the_output_error_swarm_reports_progress_within_the_job(one_case):
    seen = []
    fit_runs(one_case, FitOptions(compare=("legacy",), objective="output-error", **QUICK),
             callback=lambda p: seen.append((p.stage, p.fraction)))
    stages = [s for s, _ in seen]
    assert "output-error" in stages and stages[-1] == "done"
    fractions = [f for _, f in seen]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert max(f for s, f in seen if s != "done") <= 1.0


def test_an_unstable_loop_is_scored_none_with_its_reason_and_time(one_case, report):
    model = get_model("velocity")
    theta = _theta(model, report.load_case(10000.0).parameters)
    theta[model.param_names.index("A23")] = -2e6
    ev = evaluate_closed_loop(model, theta, one_case)
    assert ev.available and ev.summary["unstable"] == len(one_case) and ev.summary["stable"] == 0
    assert ev.summary["fx_nrmse_pct_mean"] is None
    for d in ev.per_run.values():
        assert d["stable"] is False and d["fx_nrmse_pct"] is None
        assert d["reason"] in ("diverged", "no mass", "no convergence")
        assert 0.0 <= d["unstable_at_s"] <= one_case[0].time_s[-1]


def test_a_loop_is_remembered_for_the_same_run_objects_only(one_case, report):
    model = get_model("velocity")
    theta = _theta(model, report.load_case(10000.0).parameters)
    first = evaluate_closed_loop(model, theta, one_case)
    first.per_run[one_case[0].name]["fx_nrmse_pct"] = -1.0  # a caller's change stays its own
    second = evaluate_closed_loop(model, theta, list(one_case))
    assert second.result is first.result
    assert second.per_run[one_case[0].name]["fx_nrmse_pct"] > 0
    fresh = evaluate_closed_loop(model, theta, [build_run(r.raw) for r in one_case])
    assert fresh.result is not first.result and fresh.per_run == second.per_run
    other = evaluate_closed_loop(model, theta * 1.01, one_case)
    assert other.result is not first.result and other.per_run != second.per_run


def test_runs_csv_carries_the_closed_loop_scores(report):
    rows = list(csv.DictReader(io.StringIO(per_run_csv(report))))
    assert len(rows) == 4
    for row in rows:
        loop = report.load_case(float(row["payload_kg"])).per_run_by_name()[row["run"]].closed_loop
        assert float(row["closed_loop_fx_nrmse_pct"]) == loop["fx_nrmse_pct"]
        assert float(row["closed_loop_stop_distance_error_m"]) == loop["stop_distance_error_m"]
        assert row["closed_loop_stable"] == "true" and row["closed_loop_reason"] == ""
