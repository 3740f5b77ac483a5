"""The lagged model's variable-projection polish against the polish on the full residual.

``optim.polish.profiled_polish`` minimises over ``(tau, zeta)`` alone the profiled cost of the
fast normal equations and evaluates the result once on the exact path; ``optim.polish.polish``
(least squares on the residual of the simulator's predictions over every free parameter, a
finite-difference Jacobian) is the reference. Required: the polished cost equals the exact
evaluation at the same parameters within 0.01 %, and is no worse than the reference's beyond
0.01 %, on the reference runs, at 1 kHz, and with noise, grade and unequal sample intervals.
``python -m pytest tests/optim/test_polish_profiled.py -s`` prints the measured differences.

Both polishes are local. The profile of some load cases has several valleys (with a window
that starts after the brake onset it ripples along ``zeta``), and from a start between them
either polish may end in either; so the comparison with the reference is made from the start a
fit gives the polish, its swarm's best, and from fixed starts only on the reference runs, whose
profile has one valley there.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.hitch import get_model
from model.reference import simulate_braking
from model.run import build_run
from model.simulate import LoadCaseSimulator
from optim import pso
from optim.budget import UnbudgetedSlot
from optim.fit import FitOptions
from optim.objective import ParameterLayout, SeparableObjective, SimulatorObjective
from optim.polish import polish, profiled_polish, uncertainty
from optim.solve import solve

REQUIRED = 1e-4
"""0.01 % of cost."""


def _exact_cost(model, runs, theta, **kwargs) -> float:
    """The cost of ``theta`` (all parameters) on a simulator whose every path is the
    convolution."""
    sim = LoadCaseSimulator(model, runs, exact=True, **kwargs)
    r = sim.residuals(theta[None, :])[0]
    return float(np.sqrt(np.sum(sim.sample_weights * r * r) / sim.weight_sum))


def _grid_start(sep, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The lowest point of a coarse grid of the profile (7 x 7, tau spaced quadratically from
    0): a start in the valley a fit's swarm would hand the polish. The profile can have more
    than one valley (e.g. zeta near 0.3 and zeta at its bound 2), and a local polish from a
    point between them may end in either."""
    u = np.linspace(0.0, 1.0, 7)
    taus, zetas = hi[0] * u * u, lo[1] * (hi[1] / lo[1]) ** u
    grid = np.array([(t, z) for t in taus for z in zetas])
    return grid[int(np.argmin(sep(grid)))]


def _both(model, runs, start_nl, **kwargs):
    """The profiled polish and the reference polish from one start (the start's linear
    coefficients the least-squares ones at ``start_nl``; ``None``: :func:`_grid_start`)."""
    sim = LoadCaseSimulator(model, runs, **kwargs)
    assert sim.fast_normal_equations
    layout = ParameterLayout.build(model)
    sep = SeparableObjective(model, sim, layout)
    evaluator = SimulatorObjective(model, sim, layout)
    lo, hi = model.default_bounds(runs)
    if start_nl is None:
        start_nl = _grid_start(sep, *model.nonlinear_bounds(runs))
    start = sep.assemble(np.atleast_2d(start_nl))[0]
    bounded = np.isin(layout.free, model.nonlinear_index)
    log = bounded & pso.log_scaled(lo, hi)[layout.free]
    fast = profiled_polish(sep, evaluator, start, lo, hi, log=log)
    ref = polish(evaluator, start, lo, hi, bounded=bounded, log=log)
    return fast, ref, evaluator, layout


def _check(model, runs, label, start_nl, *, against_reference=True, **kwargs):
    fast, ref, evaluator, layout = _both(model, runs, start_nl, **kwargs)
    theta = layout.full(fast.theta_free)
    exact = _exact_cost(model, runs, theta, **kwargs)
    worse = (fast.cost_rms_N - ref.cost_rms_N) / ref.cost_rms_N
    print(f"\n{label}: profiled polish {fast.cost_rms_N:.10g} N (exact evaluation "
          f"{exact:.10g} N, profiled cost {fast.fast_path_cost_error:.1e} from it), reference "
          f"polish {ref.cost_rms_N:.10g} N ({worse:+.1e}); {fast.nfev} profiled points against "
          f"{ref.nfev} residual evaluations")
    assert fast.accepted and fast.success, fast.message
    assert "variable projection over tau, zeta" in fast.message
    assert abs(fast.cost_rms_N - exact) <= REQUIRED * exact
    assert fast.fast_path_cost_error is not None and fast.fast_path_cost_error <= REQUIRED
    assert abs(fast.profiled_cost_rms_N - exact) <= REQUIRED * exact
    if against_reference:
        assert worse <= REQUIRED
    assert fast.cost_rms_N <= fast.cost_before_rms_N
    # The reported cost is the evaluator's own (the simulator's predictions) at the point.
    assert fast.cost_rms_N == evaluator.cost_full(fast.theta_free)
    lo, hi = model.nonlinear_bounds(runs)
    nl = theta[model.nonlinear_index]
    assert np.all((nl >= lo) & (nl <= hi))
    return fast, ref, evaluator


@pytest.mark.parametrize("start_nl", [(0.05, 0.7), (0.3, 1.5)])
def test_reference_runs(reference_runs_20t, start_nl):
    _check(get_model("lagged"), reference_runs_20t, f"reference 40 Hz from {start_nl}", start_nl)


def test_reference_runs_from_the_static_model(reference_runs_20t):
    """From the grid's lowest point (here tau = 0, the static model) each polish ends in a
    valley of its own (the reference's trust region and the profile's quasi-Newton take
    different first steps): exact, not compared."""
    _check(get_model("lagged"), reference_runs_20t, "reference 40 Hz from the grid", None,
           against_reference=False)


def test_noise_grade_and_unequal_intervals(runs_20t_mixed_rates):
    assert len({r.dt_s for r in runs_20t_mixed_rates}) == 3
    _check(get_model("lagged"), runs_20t_mixed_rates, "noise, grade, 40/100/500 Hz", None,
           against_reference=False, window_s=(0.0, 9.0))


def test_window_and_weights(reference_runs_20t):
    weights = {reference_runs_20t[0].name: 3.0, reference_runs_20t[2].name: 0.25}
    _check(get_model("lagged"), reference_runs_20t, "window 0.5..9 s, weights", None,
           against_reference=False, window_s=(0.5, 9.0), weights=weights)


@pytest.fixture(scope="module")
def khz_runs():
    raws = simulate_braking([(20000.0, 60.0), (20000.0, 100.0)], interval_s=0.001)
    return [build_run(r) for r in raws]


def test_one_kilohertz(khz_runs):
    _check(get_model("lagged"), khz_runs, "1 kHz", None, against_reference=False,
           window_s=(0.0, 9.0))


def test_other_bases(runs_20t_mixed_rates):
    _check(get_model("lagged", base="two-mode"), runs_20t_mixed_rates, "two-mode base", None,
           against_reference=False, window_s=(-0.5, None))


def test_standard_errors_are_those_of_the_residual(reference_runs_20t):
    """The Jacobian the polish hands on (design columns, central differences in tau and zeta)
    gives the standard errors of a plain forward-difference Jacobian of the exact residual at
    the same point."""
    fast, _, evaluator = _check(get_model("lagged"), reference_runs_20t, "standard errors",
                                (0.05, 0.7))
    theta = fast.theta_free
    r0 = evaluator.residual(theta)
    J = np.empty((r0.size, theta.size))
    for j in range(theta.size):
        step = 1e-7 * max(abs(theta[j]), 1e-3)
        t = theta.copy()
        t[j] += step
        J[:, j] = (evaluator.residual(t) - r0) / step
    a = uncertainty(evaluator, theta, fast.jacobian)
    b = uncertainty(evaluator, theta, J)
    np.testing.assert_allclose(a.std_errors, b.std_errors, rtol=1e-3)
    np.testing.assert_allclose(a.correlation, b.correlation, atol=1e-3)


def test_start_kept_when_nothing_is_lower(reference_runs_20t):
    """From its own result the polish ends where it started or lower, never above."""
    fast, _, evaluator = _check(get_model("lagged"), reference_runs_20t, "restart", (0.05, 0.7))
    model = get_model("lagged")
    sim = evaluator.sim
    layout = ParameterLayout.build(model)
    lo, hi = model.default_bounds(reference_runs_20t)
    log = np.isin(layout.free, model.nonlinear_index) & pso.log_scaled(lo, hi)[layout.free]
    again = profiled_polish(SeparableObjective(model, sim, layout), evaluator, fast.theta_free,
                            lo, hi, log=log)
    assert again.cost_rms_N <= fast.cost_rms_N
    assert again.cost_rms_N == pytest.approx(fast.cost_rms_N, rel=1e-12)


@pytest.mark.parametrize("case", [
    "reference", "window and weights", "noise, grade, 40/100/500 Hz",
    pytest.param("1 kHz", marks=pytest.mark.slow)])
def test_solve_polishes_a_lagged_fit_by_variable_projection(reference_runs_20t, runs_20t_mixed_rates,
                                                             khz_runs, case):
    """In a fit (from the swarm's best): the profiled polish's cost is the exact evaluation's
    and no worse than the reference polish's from the same start."""
    runs, kwargs = {
        "reference": (reference_runs_20t, {}),
        "window and weights": (reference_runs_20t, {
            "window_s": (0.5, 9.0),
            "weights": {reference_runs_20t[0].name: 3.0, reference_runs_20t[2].name: 0.25}}),
        "noise, grade, 40/100/500 Hz": (runs_20t_mixed_rates, {"window_s": (0.0, 9.0)}),
        "1 kHz": (khz_runs, {"window_s": (0.0, 9.0)}),
    }[case]
    model = get_model("lagged")
    options = FitOptions(model="lagged", particles=20, iterations=30, restarts=2, seed=3,
                         cross_validate=False, **kwargs)
    solved = solve(model, runs, options, UnbudgetedSlot(), polish=True)
    assert solved.polish.message.startswith("variable projection over tau, zeta")
    exact = _exact_cost(model, runs, solved.theta, window_s=kwargs.get("window_s"),
                        weights=kwargs.get("weights"))
    assert abs(solved.cost_rms_N - exact) <= REQUIRED * exact
    assert solved.polish.fast_path_cost_error <= REQUIRED
    assert solved.cost_rms_N <= solved.pso_cost_rms_N
    free = solved.layout.free
    start = solved.objective.assemble(solved.swarm.x[None, :])[0]
    bounded = np.isin(free, model.nonlinear_index)
    ref = polish(solved.evaluator, start, solved.lower[free], solved.upper[free],
                 bounded=bounded, log=bounded & np.isin(free, solved.log_searched))
    print(f"\n{case}, in a fit: profiled polish {solved.cost_rms_N:.10g} N, exact "
          f"{exact:.10g} N, reference polish {ref.cost_rms_N:.10g} N")
    assert solved.cost_rms_N <= ref.cost_rms_N * (1.0 + REQUIRED)


def test_a_bounded_linear_coefficient_keeps_the_full_polish(reference_runs_20t):
    """The profile's per-point least squares knows no bounds: a bound of the user's on a
    linear coefficient is kept by the polish on the full residual."""
    model = get_model("lagged")
    options = FitOptions(model="lagged", particles=20, iterations=20, restarts=1, seed=3,
                         cross_validate=False, bounds={"A22": (0.0, 5000.0)})
    solved = solve(model, reference_runs_20t, options, UnbudgetedSlot(), polish=True)
    assert "variable projection" not in solved.polish.message
    assert solved.polish.fast_path_cost_error is None
