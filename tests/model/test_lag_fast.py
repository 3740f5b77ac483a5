"""The lagged model's fast normal equations against the convolution (the exact reference).

``LoadCaseSimulator.normal_equations`` of a lagged model comes from per-run statistics and the
lag's two-state realisation (``model/lag_statistics.py``); ``normal_equations_exact`` (or
``exact=True``) convolves every design column with every particle's kernel. The requirement is
the same cost within 0.01 %. Measured (``python -m pytest tests/model/test_lag_fast.py -s``
prints the largest relative difference of each case): 1.4e-6 at 1 kHz and 4e-7 at 40 Hz, both at
the slowest, lightly damped lag of the box (tau at its maximum, zeta 0.1); for tau below 0.3 s
at most 3e-11 (the three 20 t reference stops at 40 Hz and two at 1 kHz). Those largest differences are the convolution's: least squares by QR on columns
lagged sample by sample (``naive_lag``) agrees with the fast path to 2e-8 there and differs
from the convolution by 1.5e-6 (its step kernel ``1 - (E_j - E_{j+1}) / dt`` loses digits as
``wn dt`` gets small); ``test_slowest_lag_against_the_recursion`` checks that at 40 Hz. The
tolerance below is 1e-5, ten times tighter than the requirement.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.hitch import get_model
from model.hitch.lag import foh_realization, naive_lag, second_order_modes
from model.reference import simulate_braking
from model.run import build_run
from model.simulate import LoadCaseSimulator
from optim.budget import UnbudgetedSlot
from optim.fit import FitOptions
from optim.objective import ParameterLayout, SeparableObjective
from optim.solve import solve

COST_RTOL = 1e-5
"""Fast against exact cost; the requirement is 1e-4 (0.01 %)."""

ZETAS = (0.1, 0.5, 0.999999, 1.0, 1.000001, 1.4, 2.0)


def _taus(tau_max: float) -> list[float]:
    return [0.0, 1e-7, 1e-4, 2e-3, 0.011, 0.05, 0.3, tau_max]


def _lag_grid(model, runs) -> np.ndarray:
    """Every (tau, zeta) of the grid, other nonlinear parameters (K2) at their bounds' middle."""
    lo, hi = model.nonlinear_bounds(runs)
    pts = []
    for tau in _taus(float(hi[0])):
        for zeta in ZETAS:
            p = 0.5 * (lo + hi)
            p[0], p[1] = tau, zeta
            pts.append(p)
    return np.array(pts)


def _costs(model, runs, theta_nl, **kwargs):
    layout = ParameterLayout.build(model)
    fast = LoadCaseSimulator(model, runs, **kwargs)
    exact = LoadCaseSimulator(model, runs, exact=True, **kwargs)
    assert fast.fast_normal_equations and not exact.fast_normal_equations
    return (SeparableObjective(model, fast, layout)(theta_nl),
            SeparableObjective(model, exact, layout)(theta_nl), fast, exact)


def _check(model, runs, label, **kwargs):
    theta_nl = _lag_grid(model, runs)
    c_fast, c_exact, fast, exact = _costs(model, runs, theta_nl, **kwargs)
    rel = np.abs(c_fast - c_exact) / c_exact
    print(f"\n{label}: fast vs exact cost, largest relative difference {rel.max():.2e} at "
          f"tau, zeta = {theta_nl[np.argmax(rel), :2]}")
    assert np.all(np.isfinite(c_fast))
    assert rel.max() <= COST_RTOL, theta_nl[np.argmax(rel)]
    # The normal equations themselves, entry by entry against their scale.
    a, b = fast.normal_equations(theta_nl), exact.normal_equations_exact(theta_nl)
    scale = np.abs(b.gram).max(axis=(1, 2))[:, None, None]
    assert np.max(np.abs(a.gram - b.gram) / scale) <= 1e-10
    mscale = np.abs(b.moment).max(axis=1)[:, None]
    assert np.max(np.abs(a.moment - b.moment) / mscale) <= 1e-10
    assert a.yy == b.yy and a.weight_sum == b.weight_sum


def test_reference_runs(reference_runs_20t):
    _check(get_model("lagged"), reference_runs_20t, "reference 40 Hz")


def test_reference_runs_window_and_weights(reference_runs_20t):
    weights = {reference_runs_20t[0].name: 3.0, reference_runs_20t[2].name: 0.25}
    _check(get_model("lagged"), reference_runs_20t, "window 0.5..9 s, weights",
           window_s=(0.5, 9.0), weights=weights)


def test_zero_weight_run(reference_runs_20t):
    _check(get_model("lagged"), reference_runs_20t, "a run of weight 0",
           weights={reference_runs_20t[1].name: 0.0})


def test_noise_grade_and_unequal_intervals(runs_20t_mixed_rates):
    assert len({r.dt_s for r in runs_20t_mixed_rates}) == 3
    _check(get_model("lagged"), runs_20t_mixed_rates, "noise, grade, 40/100/500 Hz", window_s=(0.0, 9.0))


@pytest.mark.parametrize("opts", [{"fz_source": "load-transfer"}, {"base": "two-mode"},
                                  {"base": "legacy"}])
def test_other_bases_and_load_transfer(runs_20t_mixed_rates, opts):
    _check(get_model("lagged", **opts), runs_20t_mixed_rates, f"lagged {opts}", window_s=(-0.5, None))


def test_one_kilohertz():
    raws = simulate_braking([(20000.0, 60.0), (20000.0, 100.0)], interval_s=0.001)
    _check(get_model("lagged"), [build_run(r) for r in raws], "1 kHz", window_s=(0.0, 9.0))


@pytest.mark.parametrize(("tau", "zeta"), [(None, 0.1), (0.3, 0.1), (0.011, 1.0)])
def test_slowest_lag_against_the_recursion(reference_runs_20t, tau, zeta):
    """At the slowest lags the fast path is closer than the convolution to least squares (QR)
    on the columns lagged sample by sample."""
    model = get_model("lagged")
    tau = model.nonlinear_bounds(reference_runs_20t)[1][0] if tau is None else tau
    theta_nl = np.array([[tau, zeta]])
    c_fast, c_exact, fast, _ = _costs(model, reference_runs_20t, theta_nl)
    cols, ys = [], []
    for run, inp in zip(reference_runs_20t, fast.inputs, strict=True):
        cols.append(np.column_stack([naive_lag(x, 2.0 * zeta / tau, zeta, run.dt_s)
                                     for x in inp.design0.T]))
        ys.append(run.hitch_fx_N)
    Z, y = np.vstack(cols), np.concatenate(ys)
    coef = np.linalg.lstsq(Z, y, rcond=None)[0]
    c_ref = float(np.sqrt(np.mean((Z @ coef - y) ** 2)))
    fast_err, exact_err = abs(c_fast[0] - c_ref) / c_ref, abs(c_exact[0] - c_ref) / c_ref
    print(f"\ntau {tau:g}, zeta {zeta:g}: fast {fast_err:.1e}, convolution {exact_err:.1e} from "
          "the recursion")
    assert fast_err <= 1e-7
    assert fast_err <= max(exact_err, 1e-9)


def test_no_lag_is_the_static_model(reference_runs_20t):
    """tau = 0 is no lag: the static model's normal equations (to the summation's rounding)."""
    lagged, velocity = get_model("lagged"), get_model("velocity")
    sim = LoadCaseSimulator(lagged, reference_runs_20t)
    ne = sim.normal_equations(np.array([[0.0, 0.7], [0.01, 0.7]]))
    static = LoadCaseSimulator(velocity, reference_runs_20t).normal_equations()
    np.testing.assert_allclose(ne.gram[0], static.gram, rtol=1e-13)
    np.testing.assert_allclose(ne.moment[0], static.moment, rtol=1e-13)
    assert not np.allclose(ne.gram[1], static.gram, rtol=1e-6)


@pytest.mark.parametrize(("wn", "zeta", "dt"), [
    (5.0, 0.3, 0.025), (3.0, 1.0, 0.001), (3.0, 1.0 - 1e-9, 0.001), (3.0, 1.0 + 1e-9, 0.001),
    (400.0, 2.0, 0.001), (0.167, 0.1, 0.001), (2e4, 0.7, 0.025), (10.0, 1.5, 0.01)])
def test_realization_is_the_van_loan_recursion(wn, zeta, dt):
    """The realisation's impulse response is the sample-by-sample first-order-hold lag's."""
    n = 2000
    u = np.zeros(n)
    u[1] = 1.0
    g = naive_lag(u, wn, zeta, dt)[1:]
    real = foh_realization([wn], [zeta], dt)
    c, s = second_order_modes([wn], [zeta], np.arange(n - 2) * dt)
    g_model = np.concatenate([real.D, real.B[0, 0] * c[0] + real.JB[0, 0] * s[0]])
    assert np.max(np.abs(g - g_model)) <= 1e-11 * np.max(np.abs(g))
    # rho[l] = sum_s g[s] g[s + l] and the Gramian where the response dies out within n samples
    if real.n_memory[0] < n // 2:
        rho = np.array([g[: n - 1 - lag] @ g[lag:] for lag in range(4)])
        model_rho = np.concatenate([real.rho0, real.rho_c * c[0, :3] + real.rho_s * s[0, :3]])
        np.testing.assert_allclose(model_rho, rho, rtol=1e-10, atol=1e-14 * rho[0])


def test_swarm_best_and_polish_are_exact(reference_runs_20t):
    """A lagged fit: the swarm's best (fast path) and the polished cost (the evaluator's) equal
    the exact evaluation at the same parameters within 0.01 %."""
    model = get_model("lagged")
    options = FitOptions(model="lagged", particles=20, iterations=30, restarts=2, seed=3,
                         cross_validate=False)
    solved = solve(model, reference_runs_20t, options, UnbudgetedSlot(), polish=True)
    assert solved.fast_path_cost_error is not None and solved.fast_path_cost_error <= 1e-4
    exact = LoadCaseSimulator(model, reference_runs_20t, exact=True)
    layout = solved.layout
    sep = SeparableObjective(model, exact, layout)
    swarm_exact = sep(solved.swarm.x[None, :])[0]
    assert abs(solved.swarm.cost - swarm_exact) <= 1e-4 * swarm_exact
    r = exact.residuals(solved.theta[None, :])[0]
    polished_exact = float(np.sqrt(np.sum(exact.sample_weights * r * r) / exact.weight_sum))
    assert abs(solved.cost_rms_N - polished_exact) <= 1e-4 * polished_exact
    print(f"\nswarm best: fast {solved.swarm.cost:.10g} N, exact {swarm_exact:.10g} N "
          f"(recorded error {solved.fast_path_cost_error:.2e}); polished {solved.cost_rms_N:.10g} "
          f"N, exact {polished_exact:.10g} N")


def test_simulators_of_one_run_share_its_statistics(reference_runs_20t):
    """A fold's simulator reuses the statistics of the load case's (same run, columns and
    window); another window or other columns do not, and the shared ones give the same
    normal equations as freshly built ones."""
    model = get_model("lagged")
    theta_nl = np.array([[0.02, 0.7], [0.4, 1.3]])
    whole = LoadCaseSimulator(model, reference_runs_20t)
    whole.normal_equations(theta_nl)
    fold = LoadCaseSimulator(model, reference_runs_20t[1:])
    fold.normal_equations(theta_nl)
    assert fold._lag_statistics()[0] is whole._lag_statistics()[1]
    windowed = LoadCaseSimulator(model, reference_runs_20t[1:], window_s=(0.0, 9.0))
    assert windowed._lag_statistics()[0] is not whole._lag_statistics()[1]
    legacy = LoadCaseSimulator(get_model("lagged", base="legacy"), reference_runs_20t[1:])
    assert legacy._lag_statistics()[0] is not whole._lag_statistics()[1]
    exact = LoadCaseSimulator(model, reference_runs_20t[1:], exact=True)
    a, b = fold.normal_equations(theta_nl), exact.normal_equations_exact(theta_nl)
    np.testing.assert_allclose(a.gram, b.gram, rtol=1e-9, atol=1e-10 * np.abs(b.gram).max())
