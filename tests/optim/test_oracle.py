"""The least-squares oracle: exact optimum, rank, gap."""

from __future__ import annotations

import numpy as np
import pytest

from model.hitch import get_model
from optim.fit import ORACLE_BELOW_NOTE_PCT, FitOptions, fit_runs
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


def _nearly_collinear(runs, rel: float, *, along_null_N: float):
    """F_zh a constant plus a ``rel`` wobble, so B24 F_zh is the offset column to ``rel``
    (condition number ~ 1 / rel); ``along_null_N`` of that wobble's shape added to F_xh gives the
    data something only the nearly null direction can fit."""
    rng = np.random.default_rng(0)
    out = []
    for r in runs:
        wobble = np.sin(np.linspace(0.0, 7.0, r.n_samples))
        if along_null_N:
            out.append(r.replace(hitch_fz_N=147e3 * (1 + rel * wobble),
                                 hitch_fx_N=r.hitch_fx_N + along_null_N * wobble))
        else:
            out.append(r.replace(hitch_fz_N=147e3 * (1 + rel * (wobble + rng.standard_normal(r.n_samples)))))
    return out


@pytest.mark.parametrize("rel,along_null_N", [(1e-13, 0.0), (1e-12, 2000.0), (1e-13, 2000.0)],
                         ids=["cond-3e13", "cond-7e12-signal", "cond-7e13-signal"])
def test_oracle_is_the_minimum_of_a_nearly_collinear_design(load_case_runs, rel, along_null_N):
    """At condition numbers ~1e13 lstsq's default rcond (eps x samples ~ 1e-12) dropped a
    direction the data determine, and the polished fit came out below the "optimum" (-0.03 %
    here, -20 % when F_xh has a component only that direction fits). The oracle must be the
    minimum: no fitted cost below it by more than rounding."""
    model = get_model("velocity")
    runs = _nearly_collinear(load_case_runs, rel, along_null_N=along_null_N)
    obj = LinearObjective(model, build_simulator(model, runs), ParameterLayout.build(model))
    o = least_squares_optimum(obj)
    assert o.condition_number > 1e12
    assert o.rank == 6
    # Never above what lstsq's truncated solution reaches, and not above any nearby point.
    A, t = obj.design_weighted, obj.target_weighted
    norms = np.linalg.norm(A, axis=0)
    truncated = np.linalg.lstsq(A / norms, t, rcond=None)[0] / norms
    assert o.cost_rms_N <= obj.cost_full(truncated) + o.rounding_rms_N
    rng = np.random.default_rng(1)
    for _ in range(20):
        other = o.theta_free * (1 + 1e-6 * rng.standard_normal(6))
        assert obj.cost_full(other) >= o.cost_rms_N - (o.rounding_rms_N + obj.cost_rounding_N(other))
    # The fit: PSO plus polish never beats the oracle beyond their rounding. The bounds are worst
    # cases; the n samples' rounding errors are independent, so the cost is typically off by the
    # bound over sqrt(n) (the old oracle was below the fit by 14x to 150x that).
    lc = fit_runs(runs, FitOptions(compare=(), cross_validate=False)).load_cases[0]
    theta_free = np.array([lc.parameters[n] for n in model.param_names])
    bound = lc.oracle_rounding_rms_N + obj.cost_rounding_N(theta_free)
    rounding = bound / np.sqrt(lc.n_samples)
    assert lc.oracle_cost_rms_N == pytest.approx(o.cost_rms_N, rel=1e-12)
    assert lc.cost_rms_N >= lc.oracle_cost_rms_N - rounding, (lc.cost_rms_N, lc.oracle_cost_rms_N, rounding)
    assert lc.oracle_gap_pct >= -100 * rounding / lc.oracle_cost_rms_N
    # Below it by more than the note's threshold (a few 1e-9 relative is the costs' own
    # rounding, computed from the runs' factors), the report explains it.
    if lc.oracle_gap_pct < -ORACLE_BELOW_NOTE_PCT:
        assert any("below the least-squares optimum" in w and "within their rounding" in w
                   for w in lc.warnings)


def test_rounding_bound_is_negligible_for_a_well_posed_fit(load_case_runs):
    model = get_model("velocity")
    obj = LinearObjective(model, build_simulator(model, load_case_runs), ParameterLayout.build(model))
    o = least_squares_optimum(obj)
    assert 0 < o.rounding_rms_N < 1e-9 * o.cost_rms_N
