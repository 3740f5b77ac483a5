"""The three evaluators of the load-case cost agree with each other and with the plain reference."""

from __future__ import annotations

import numpy as np
import pytest

from model.hitch import MODELS, get_model
from model.hitch_naive import naive_residual_rms
from optim.objective import (
    LinearObjective,
    ParameterLayout,
    SeparableObjective,
    SimulatorObjective,
    build_simulator,
    make_objective,
)

WINDOW = (0.0, 9.0)
WEIGHTS = {"BR20060": 2.0, "BR20100": 0.5}


@pytest.fixture(scope="module")
def runs(braking_runs):
    return braking_runs(trailer_accel=True)


def swarm(model, runs, n=7, seed=0):
    lo, hi = model.default_bounds(runs)
    rng = np.random.default_rng(seed)
    return lo + (hi - lo) * rng.random((n, lo.size))


# Every catalogue model that is linear in its coefficients (with its default options).
LINEAR_MODELS = [name for name in MODELS if get_model(name).is_linear]


@pytest.mark.parametrize("name", LINEAR_MODELS)
def test_sufficient_statistics_equal_the_plain_residual(runs, name):
    model = get_model(name)
    sim = build_simulator(model, runs, window_s=WINDOW, weights=WEIGHTS)
    layout = ParameterLayout.build(model)
    theta = swarm(model, runs)
    fast = LinearObjective(model, sim, layout)(theta)
    plain = SimulatorObjective(model, sim, layout)(theta)
    naive = naive_residual_rms(model, theta, runs, window_s=WINDOW, weights=WEIGHTS)
    np.testing.assert_allclose(fast, naive, rtol=1e-9)
    np.testing.assert_allclose(plain, naive, rtol=1e-12)
    assert make_objective(model, sim, layout).mode == "sufficient-statistics"


def test_fixed_parameters_are_removed_from_the_search(runs):
    model = get_model("velocity")
    sim = build_simulator(model, runs)
    layout = ParameterLayout.build(model, {"A23": 0.5, "O_ff": -1000.0})
    assert layout.free_names == ("A21", "A22", "B24", "C25")
    theta_free = swarm(model, runs)[:, layout.free]
    full = layout.full(theta_free)
    assert np.all(full[:, 2] == 0.5) and np.all(full[:, 5] == -1000.0)
    obj = LinearObjective(model, sim, layout)
    np.testing.assert_allclose(obj(theta_free), naive_residual_rms(model, full, runs), rtol=1e-9)
    # residual(), cost_full() and the design Jacobian agree.
    t = theta_free[0]
    r = obj.residual(t)
    assert np.sqrt(r @ r) == pytest.approx(obj.cost_full(t), rel=1e-10)
    np.testing.assert_allclose(obj.jacobian(t) @ t - obj.target_weighted, r, rtol=1e-9, atol=1e-9)
    with pytest.raises(KeyError, match="A99"):
        ParameterLayout.build(model, {"A99": 1.0})


def test_linear_objective_of_a_nonlinear_model_with_its_nonlinear_parameters_fixed(runs):
    model = get_model("velocity", fz_source="load-transfer")
    sim = build_simulator(model, runs)
    layout = ParameterLayout.build(model, {"K2": 0.8})
    obj = make_objective(model, sim, layout)
    assert isinstance(obj, LinearObjective)
    theta = swarm(model, runs)
    theta[:, -1] = 0.8
    np.testing.assert_allclose(obj(theta[:, layout.free]), naive_residual_rms(model, theta, runs),
                               rtol=1e-9)
    with pytest.raises(ValueError, match="K2"):
        LinearObjective(model, sim, ParameterLayout.build(model))


@pytest.mark.parametrize("name,options", [("lagged", {}), ("velocity", {"fz_source": "load-transfer"}),
                                          ("lagged", {"fz_source": "load-transfer"})])
def test_simulator_objective_of_nonlinear_models_matches_the_naive_one(runs, name, options):
    model = get_model(name, **options)
    sim = build_simulator(model, runs, window_s=WINDOW, weights=WEIGHTS)
    layout = ParameterLayout.build(model)
    theta = swarm(model, runs, n=4)
    np.testing.assert_allclose(SimulatorObjective(model, sim, layout)(theta),
                               naive_residual_rms(model, theta, runs, window_s=WINDOW, weights=WEIGHTS),
                               rtol=1e-8)


@pytest.mark.parametrize("name,options", [("lagged", {}), ("velocity", {"fz_source": "load-transfer"})])
def test_separable_cost_is_the_least_squares_cost_at_those_nonlinear_values(runs, name, options):
    model = get_model(name, **options)
    sim = build_simulator(model, runs, weights=WEIGHTS)
    layout = ParameterLayout.build(model, {"A23": 0.0})
    sep = SeparableObjective(model, sim, layout)
    assert [model.param_names[i] for i in sep.search_index] == [
        n for n in model.param_names if n in ("tau", "zeta", "K2")]
    lo, hi = model.nonlinear_bounds(runs)
    x = lo + (hi - lo) * np.random.default_rng(3).random((5, lo.size))
    costs = sep(x)
    free = sep.assemble(x)
    full = SimulatorObjective(model, sim, layout)
    # The assembled vectors have exactly the separable cost ...
    np.testing.assert_allclose(full(free), costs, rtol=1e-7)
    # ... and it is the least-squares optimum for fixed nonlinear values.
    for k in range(2):
        fixed = {"A23": 0.0, **{model.param_names[i]: x[k, j] for j, i in enumerate(sep.search_index)}}
        lin_layout = ParameterLayout.build(model, fixed)
        lin = LinearObjective(model, sim, lin_layout)
        best = np.linalg.lstsq(lin.design_weighted, lin.target_weighted, rcond=None)[0]
        assert costs[k] == pytest.approx(lin.cost_full(best), rel=1e-7)


def test_separable_needs_a_free_nonlinear_parameter(runs):
    model = get_model("lagged")
    sim = build_simulator(model, runs)
    layout = ParameterLayout.build(model, {"tau": 0.14, "zeta": 0.7})
    with pytest.raises(ValueError, match="nonlinear"):
        SeparableObjective(model, sim, layout)
    assert isinstance(make_objective(model, sim, layout, "separable"), LinearObjective)
    with pytest.raises(ValueError, match="method"):
        make_objective(model, sim, layout, "newton")


def test_sufficient_statistics_cost_does_not_grow_with_samples(braking_runs):
    """The swarm's cost is O(P k^2): the statistics are the same size at 40 Hz and 1 kHz."""
    model = get_model("velocity")
    slow = braking_runs(rate_hz=40.0)
    fast = braking_runs(rate_hz=1000.0)
    layout = ParameterLayout.build(model)
    a = LinearObjective(model, build_simulator(model, slow), layout)
    b = LinearObjective(model, build_simulator(model, fast), layout)
    assert a.G.shape == b.G.shape == (6, 6) and a.b.shape == b.b.shape == (6,)
    theta = swarm(model, fast, n=5)
    np.testing.assert_allclose(b(theta), naive_residual_rms(model, theta, fast), rtol=1e-9)
