"""Polish, standard errors, correlations, identifiability warnings."""

from __future__ import annotations

import numpy as np
import pytest

from model.hitch import get_model
from optim.objective import LinearObjective, ParameterLayout, SimulatorObjective, build_simulator
from optim.oracle import least_squares_optimum
from optim.polish import identifiability_warnings, polish, uncertainty

TRUE = [150.0, 21000.0, 0.2, 0.3, 8000.0, -40000.0]


def _linear(model, runs, fixed=None):
    sim = build_simulator(model, runs)
    return LinearObjective(model, sim, ParameterLayout.build(model, fixed))


def test_polish_reaches_the_oracle_from_a_rough_start(load_case_runs):
    model = get_model("velocity")
    obj = _linear(model, load_case_runs)
    o = least_squares_optimum(obj)
    lo, hi = model.default_bounds(load_case_runs)
    start = o.theta_free + 0.05 * (hi - lo)
    res = polish(obj, start, lo, hi)
    assert res.accepted and res.success
    assert res.cost_before_rms_N > 2 * o.cost_rms_N
    assert res.cost_rms_N == pytest.approx(o.cost_rms_N, rel=1e-9)


def test_polish_keeps_the_start_when_it_cannot_improve(load_case_runs):
    model = get_model("velocity")
    obj = _linear(model, load_case_runs)
    o = least_squares_optimum(obj)
    lo, hi = model.default_bounds(load_case_runs)
    res = polish(obj, o.theta_free, lo, hi)
    assert res.cost_rms_N <= res.cost_before_rms_N
    np.testing.assert_allclose(res.theta_free, o.theta_free, rtol=1e-6)


def test_standard_errors_are_the_classical_ols_ones_for_white_noise(load_case_runs, made_by):
    model = get_model("velocity")
    runs = made_by(model, TRUE, load_case_runs, noise_N=500.0, seed=1)
    obj = _linear(model, runs)
    o = least_squares_optimum(obj)
    unc = uncertainty(obj, o.theta_free, obj.jacobian(o.theta_free))
    # By hand: cov = s^2 (X'X)^-1, s^2 = SSE / (n - p), on the stacked samples.
    X = obj.sim.design_stack()
    e = X @ o.theta_free - obj.sim.y
    n, p = X.shape
    cov = (e @ e) / (n - p) * np.linalg.inv(X.T @ X)
    # White residuals: the autocorrelation inflation is (close to) 1.
    assert abs(unc.lag1_autocorrelation) < 0.1
    np.testing.assert_allclose(unc.std_errors, np.sqrt(np.diag(cov)) * np.sqrt(unc.inflation),
                               rtol=1e-6)
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    np.testing.assert_allclose(unc.correlation, corr, atol=1e-6)
    assert unc.dof == n - p


def test_smooth_residuals_inflate_the_errors(load_case_runs):
    """The synthetic runs' F_xh is not in the model's span: the residual is a smooth waveform
    whose samples are not independent, and the errors say so."""
    model = get_model("legacy")
    obj = _linear(model, load_case_runs)
    o = least_squares_optimum(obj)
    unc = uncertainty(obj, o.theta_free, obj.jacobian(o.theta_free))
    rho = unc.lag1_autocorrelation
    assert rho > 0.5
    assert unc.inflation == pytest.approx((1 + rho) / (1 - rho))
    plain = uncertainty(obj, o.theta_free, obj.jacobian(o.theta_free)).std_errors / np.sqrt(unc.inflation)
    assert np.all(unc.std_errors > 1.5 * plain)


def test_collinear_parameters_are_named_in_a_warning(load_case_runs):
    """With a constant F_zh, B24 F_zh and the offset are the same column."""
    model = get_model("velocity")
    runs = [r.replace(hitch_fz_N=np.full(r.n_samples, 147e3)) for r in load_case_runs]
    obj = _linear(model, runs)
    o = least_squares_optimum(obj)
    unc = uncertainty(obj, o.theta_free, obj.jacobian(o.theta_free))
    assert unc.condition_number > 1e12 or not np.isfinite(unc.condition_number)
    warnings = identifiability_warnings(model.param_names, unc)
    text = " ".join(warnings)
    assert "B24" in text and "O_ff" in text and "ill-conditioned" in text
    assert abs(unc.correlation[3, 5]) > 0.99


def test_no_warning_for_a_well_posed_fit(load_case_runs):
    model = get_model("velocity")
    obj = _linear(model, load_case_runs, fixed={"B24": 0.0, "A23": 0.0})
    o = least_squares_optimum(obj)
    unc = uncertainty(obj, o.theta_free, obj.jacobian(o.theta_free))
    names = ParameterLayout.build(model, {"B24": 0.0, "A23": 0.0}).free_names
    assert identifiability_warnings(names, unc) == []
    assert np.all(np.isfinite(unc.std_errors)) and unc.condition_number < 1e3


def test_nonlinear_polish_with_a_numerical_jacobian_and_bounds(load_case_runs, made_by):
    model = get_model("lagged")
    theta = [*TRUE, 2 * 0.6 / 12.0, 0.6]
    runs = made_by(model, theta, load_case_runs, noise_N=100.0, seed=2)
    sim = build_simulator(model, runs)
    layout = ParameterLayout.build(model)
    obj = SimulatorObjective(model, sim, layout)
    lo, hi = model.default_bounds(runs)
    start = np.array(theta) * np.array([1.1, 0.9, 1.0, 1.05, 1.1, 0.95, 1.15, 0.8])
    res = polish(obj, start, lo, hi, bounded=np.isin(np.arange(8), model.nonlinear_index))
    assert res.accepted and res.cost_rms_N < 0.2 * res.cost_before_rms_N
    assert lo[6] <= res.theta_free[6] <= hi[6]
    assert res.jacobian.shape == (sim.n_windowed, 8)
    assert res.theta_free[6] == pytest.approx(0.1, rel=0.05)


def test_polish_by_the_logarithm_reaches_a_slow_lag_and_reports_a_native_jacobian(load_case_runs,
                                                                                    made_by):
    """zeta refined by its logarithm from twice too damped, the delay from a third of its value;
    the Jacobian (hence the standard errors) is still per native unit, as forward differences
    show."""
    model = get_model("lagged")
    theta = [*TRUE, 2 * 0.7 / 2.0, 0.7]
    runs = made_by(model, theta, load_case_runs, noise_N=100.0, seed=3)
    sim = build_simulator(model, runs)
    obj = SimulatorObjective(model, sim, ParameterLayout.build(model))
    lo, hi = model.default_bounds(runs)
    bounded = np.isin(np.arange(8), model.nonlinear_index)
    log = np.arange(8) == 7
    start = np.array(theta) * np.array([1.1, 0.9, 1.0, 1.05, 1.1, 0.95, 0.33, 2.0])
    res = polish(obj, start, lo, hi, bounded=bounded, log=log)
    assert res.accepted and res.theta_free[6] == pytest.approx(0.7, rel=0.01)
    assert res.theta_free[7] == pytest.approx(0.7, rel=0.02)
    assert res.cost_rms_N == pytest.approx(100.0, rel=0.1)
    for j in (6, 7):
        step = 1e-5 * res.theta_free[j]
        bumped = res.theta_free.copy()
        bumped[j] += step
        fd = (obj.residual(bumped) - obj.residual(res.theta_free)) / step
        # (scipy's own forward difference in its coordinates, converted: agreement to its accuracy)
        np.testing.assert_allclose(res.jacobian[:, j], fd, rtol=0, atol=2e-3 * np.abs(fd).max())
    with pytest.raises(ValueError, match="logarithm"):
        polish(obj, start, lo, hi, bounded=bounded, log=np.ones(8, bool))
