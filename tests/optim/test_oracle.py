"""The least-squares oracle: exact optimum, rank, gap."""

from __future__ import annotations

import numpy as np
import pytest

from model.hitch import get_model
from optim.objective import LinearObjective, ParameterLayout, build_simulator
from optim.oracle import least_squares_optimum, oracle_gap_pct

TRUE = [150.0, 21000.0, 0.2, 0.3, 8000.0, -40000.0]


def test_recovers_noise_free_coefficients_exactly(load_case_runs, made_by):
    model = get_model("velocity")
    runs = made_by(model, TRUE, load_case_runs, noise_N=0.0, seed=0)
    obj = LinearObjective(model, build_simulator(model, runs), ParameterLayout.build(model))
    o = least_squares_optimum(obj)
    np.testing.assert_allclose(o.theta, TRUE, rtol=1e-6)
    assert o.cost_rms_N < 1e-6 * np.sqrt(np.mean(np.concatenate([r.hitch_fx_N for r in runs]) ** 2))
    assert o.rank == 6 and o.condition_number > 1


def test_matches_a_plain_weighted_least_squares_solve(load_case_runs):
    model = get_model("legacy")
    weights = {"BR20060": 3.0}
    sim = build_simulator(model, load_case_runs, window_s=(0.0, 9.0), weights=weights)
    layout = ParameterLayout.build(model, {"A23": 0.1})
    o = least_squares_optimum(LinearObjective(model, sim, layout))
    # The same problem written out by hand.
    X = sim.design_stack()
    w = np.sqrt(sim.sample_weights)
    y = sim.y - 0.1 * X[:, 1]
    cols = [0, 2, 3, 4]
    ref = np.linalg.lstsq(X[:, cols] * w[:, None], y * w, rcond=None)[0]
    np.testing.assert_allclose(o.theta_free, ref, rtol=1e-7)
    assert o.theta[1] == 0.1
    # No other point does better.
    obj = LinearObjective(model, sim, layout)
    rng = np.random.default_rng(0)
    others = o.theta_free * (1 + 1e-3 * rng.standard_normal((50, 4)))
    assert np.all(obj(others) >= o.cost_rms_N * (1 - 1e-12))


def test_rank_deficient_design_is_reported(load_case_runs):
    """A brake channel that is zero throughout leaves C25 undetermined."""
    model = get_model("velocity")
    runs = [r.replace(brake_MPa=np.zeros(r.n_samples)) for r in load_case_runs]
    o = least_squares_optimum(LinearObjective(model, build_simulator(model, runs),
                                              ParameterLayout.build(model)))
    assert o.rank == 5
    assert o.theta[4] == 0.0  # minimum-norm solution
    assert o.condition_number == float("inf") or o.condition_number > 1e12


def test_gap():
    assert oracle_gap_pct(101.0, 100.0) == pytest.approx(1.0)
    assert oracle_gap_pct(100.0, 100.0) == 0.0
    assert oracle_gap_pct(0.0, 0.0) == 0.0
    assert oracle_gap_pct(1.0, 0.0) == float("inf")
