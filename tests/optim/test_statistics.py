"""Every fast path of a linear fit against the exact computation from the samples it replaces.

The per-run statistics (``optim.statistics``) stand in for the samples after one pass: the
oracle, the polish, the standard errors with their autocorrelation correction, the bounds, the
rounding bound, the cross-validation folds, the compared models and the per-run scores must
equal what the samples give directly (plain numpy on the stacked design), to 1e-9 relative, on
the reference runs, on runs with noise and grade, and on a load case whose runs have unequal
sampling intervals (and with weights and a window).
"""

from __future__ import annotations

import numpy as np
import pytest

from model.formats import expand_inputs, read_run
from model.hitch import get_model
from model.simulate import LoadCaseSimulator
from optim import metrics
from optim import statistics as stats_mod
from optim.fit import FitOptions, fit_runs, plan_fit
from optim.objective import LinearObjective, ParameterLayout
from optim.oracle import least_squares_optimum
from optim.polish import polish, uncertainty
from optim.solve import _bounds, _bounds_of_statistics, speed_groups

REL = 1e-9
WINDOW = (0.0, 9.0)


@pytest.fixture(scope="module")
def reference_runs(reference_dir):
    return [read_run(path, **kw) for path, kw in expand_inputs([reference_dir])]


@pytest.fixture(scope="module")
def mixed_rate_runs(braking_runs):
    """One load case whose three speeds were sampled at 40 Hz, 100 Hz and 1 kHz."""
    return [braking_runs(speeds_kmh=(v,), rate_hz=hz, seed=k)[0]
            for k, (v, hz) in enumerate([(60.0, 40.0), (80.0, 100.0), (100.0, 1000.0)])]


def _load_case(request, name):
    """The first load case (20 t when there is one) of a named data set, three speeds."""
    if name == "mixed-rate":
        return request.getfixturevalue("mixed_rate_runs")
    runs = request.getfixturevalue({"reference": "reference_runs",
                                    "noise-grade": "noisy_grade_runs"}[name])
    return [r for r in runs if r.payload_kg == 20000.0]


DATA = ["reference", "noise-grade", "mixed-rate"]
SETTINGS = [(None, None), (WINDOW, {"BR20080": 2.0})]


class Direct:
    """The exact path: the stacked weighted design over every sample (what the statistics
    replace), with the evaluator interface the polish and the uncertainty use."""

    def __init__(self, model, runs, window_s=None, weights=None):
        names = {r.name for r in runs}
        w = {k: v for k, v in (weights or {}).items() if k in names} or None
        self.sim = LoadCaseSimulator(model, runs, window_s=window_s, weights=w)
        self.X = self.sim.design_stack()
        self.y = self.sim.y
        self.sqrt_w = np.sqrt(self.sim.sample_weights / self.sim.weight_sum)
        self.A = self.X * self.sqrt_w[:, None]
        self.t = self.y * self.sqrt_w

    def residual(self, theta):
        return self.A @ theta - self.t

    residual_from_predictions = residual
    polish_residual = residual

    def polish_jacobian(self, theta):
        return self.A

    def cost_full(self, theta):
        r = self.residual(theta)
        return float(np.sqrt(r @ r))

    def lstsq(self):
        norms = np.linalg.norm(self.A, axis=0)
        return np.linalg.lstsq(self.A / norms, self.t, rcond=None)[0] / norms


def _fast(model, runs, window_s=None, weights=None):
    stats = stats_mod.StatisticsCache().combined(model, runs, window_s, weights)
    return LinearObjective(model, None, ParameterLayout.build(model), statistics=stats)


def _close(a, b, rel=REL):
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    np.testing.assert_allclose(a, b, rtol=rel, atol=rel * np.max(np.abs(b)))


@pytest.mark.parametrize("window_s,weights", SETTINGS, ids=["whole", "window-weights"])
@pytest.mark.parametrize("data", DATA)
def test_oracle_polish_and_standard_errors_equal_the_samples(request, data, window_s, weights):
    runs = _load_case(request, data)
    model = get_model("velocity")
    direct, fast = Direct(model, runs, window_s, weights), _fast(model, runs, window_s, weights)
    assert fast.n_samples == direct.y.size
    # The oracle: the samples' least squares, its cost and the cost's rounding bound.
    best = direct.lstsq()
    orc = least_squares_optimum(fast)
    _close(orc.theta_free, best)
    assert orc.cost_rms_N == pytest.approx(direct.cost_full(best), rel=REL)
    _close(orc.singular_values, np.linalg.svd(direct.A / np.linalg.norm(direct.A, axis=0),
                                              compute_uv=False))
    rounding = (len(best) + 2) * np.finfo(float).eps * np.linalg.norm(
        np.abs(direct.A) @ np.abs(best) + np.abs(direct.t))
    assert fast.cost_rounding_N(best) == pytest.approx(rounding, rel=REL)
    # Costs anywhere, not only at the optimum.
    rng = np.random.default_rng(0)
    for _ in range(5):
        theta = best * (1 + 0.3 * rng.standard_normal(best.size))
        assert fast.cost_full(theta) == pytest.approx(direct.cost_full(theta), rel=REL)
        assert fast(theta[None, :])[0] == pytest.approx(direct.cost_full(theta), rel=1e-7)
    # The polish from a point off the optimum, on k rows and on every sample.
    start = best * (1 + 0.05 * rng.standard_normal(best.size))
    lo, hi = best - 10 * np.abs(best), best + 10 * np.abs(best)
    p_fast, p_direct = polish(fast, start, lo, hi), polish(direct, start, lo, hi)
    _close(p_fast.theta_free, p_direct.theta_free)
    assert p_fast.cost_rms_N == pytest.approx(p_direct.cost_rms_N, rel=REL)
    # Standard errors with the lag-1 correction, correlations, condition number: the sample
    # path is uncertainty() on an evaluator without statistics (the residual itself).
    u_fast = uncertainty(fast, best, fast.polish_jacobian(best))
    u_direct = uncertainty(direct, best, direct.A)
    assert u_fast.lag1_autocorrelation == pytest.approx(u_direct.lag1_autocorrelation, rel=REL)
    assert u_fast.inflation == pytest.approx(u_direct.inflation, rel=REL)
    assert u_fast.dof == u_direct.dof
    _close(u_fast.std_errors, u_direct.std_errors)
    _close(u_fast.correlation, u_direct.correlation)
    assert u_fast.condition_number == pytest.approx(u_direct.condition_number, rel=1e-7)


@pytest.mark.parametrize("data", DATA)
def test_lag1_autocorrelation_of_the_residual_equals_the_samples(request, data):
    """Plain numpy on the residual of each run (demeaned), pooled: the correction's input."""
    runs = _load_case(request, data)
    model = get_model("velocity")
    direct, fast = Direct(model, runs), _fast(model, runs)
    theta = direct.lstsq()
    e = direct.X @ theta - direct.y
    num = den = 0.0
    for sl in direct.sim.slices:
        d = e[sl] - e[sl].mean()
        num += d[1:] @ d[:-1]
        den += d @ d
    assert fast.lag1_autocorrelation(theta) == pytest.approx(num / den, rel=REL)


@pytest.mark.parametrize("data", DATA)
def test_default_bounds_from_the_statistics_equal_the_models(request, data):
    runs = _load_case(request, data)
    for name in ("velocity", "legacy", "two-mode"):
        model = get_model(name)
        stats = stats_mod.StatisticsCache().combined(model, runs, WINDOW, None)
        bounds = {model.param_names[1]: (-1e5, 1e5)}
        for a, b in zip(_bounds_of_statistics(model, stats, bounds), _bounds(model, runs, bounds),
                        strict=True):
            _close(a, b, 1e-12)


@pytest.mark.parametrize("data", DATA)
def test_scores_from_the_statistics_equal_the_metrics_of_the_samples(request, data):
    runs = _load_case(request, data)
    model = get_model("velocity")
    cache = stats_mod.StatisticsCache()
    direct = Direct(model, runs, WINDOW)
    theta = direct.lstsq() * 1.01
    pred = direct.X @ theta
    for subset in ([runs[0]], runs[1:]):
        idx = np.concatenate([np.arange(direct.sim.slices[runs.index(r)].start,
                                        direct.sim.slices[runs.index(r)].stop) for r in subset])
        p, ref = pred[idx], direct.y[idx]
        got = stats_mod.scores([cache.run(model, r, WINDOW) for r in subset], theta)
        assert got["rmse_N"] == pytest.approx(metrics.rmse(p, ref), rel=REL)
        assert got["nrmse_pct"] == pytest.approx(metrics.nrmse_pct(p, ref), rel=REL)
        assert got["r2"] == pytest.approx(metrics.r2(p, ref), rel=REL)
        assert got["rms_error_pct"] == pytest.approx(metrics.rms_error_pct(p, ref), rel=1e-7)
        assert got["rms_model_N"] == pytest.approx(metrics.rms(p), rel=REL)


@pytest.mark.parametrize("data", DATA)
def test_folds_and_compared_models_equal_least_squares_on_the_samples(request, data):
    """The report's folds (the load case's statistics without the held-out runs', no swarm) and
    the compared model (a sub-block of the primary's statistics) against plain least squares on
    the samples of the training runs and the metrics of the held-out runs' samples."""
    runs = _load_case(request, data)
    options = FitOptions(compare=("legacy",), particles=20, iterations=60, restarts=1,
                         window_s=WINDOW)
    report = fit_runs(runs, options)
    lc, comp = report.load_cases[0], report.comparison[0]
    velocity, legacy = get_model("velocity"), get_model("legacy")
    for (label, _, held), fold in zip(speed_groups(runs), lc.cross_validation, strict=True):
        assert fold.held_out == label
        train = [r for r in runs if r not in held]
        theta = Direct(velocity, train, WINDOW).lstsq()
        _close([fold.parameters[n] for n in velocity.param_names], theta)
        out = Direct(velocity, held, WINDOW)
        pred = out.X @ theta
        assert fold.rmse_N == pytest.approx(metrics.rmse(pred, out.y), rel=REL)
        assert fold.nrmse_pct == pytest.approx(metrics.nrmse_pct(pred, out.y), rel=REL)
        assert fold.r2 == pytest.approx(metrics.r2(pred, out.y), rel=REL)
    direct = Direct(legacy, runs, WINDOW)
    theta = direct.lstsq()
    _close([comp.parameters["legacy"][n] for n in legacy.param_names], theta)
    assert comp.cost_rms_N["legacy"] == pytest.approx(direct.cost_full(theta), rel=REL)
    pred = direct.X @ theta
    for run, sl in zip(direct.sim.runs, direct.sim.slices, strict=True):
        assert comp.nrmse_pct["legacy"][run.name] == pytest.approx(
            metrics.nrmse_pct(pred[sl], direct.y[sl]), rel=REL)
        assert comp.rms_error_pct["legacy"][run.name] == pytest.approx(
            metrics.rms_error_pct(pred[sl], direct.y[sl]), rel=1e-7)
    # The held-out errors the model choice ranks are the folds' (legacy's too).
    assert report.model_choice is not None
    # And the primary: its parameters are the samples' least squares, its per-run scores the
    # metrics of its one pass.
    direct = Direct(velocity, runs, WINDOW)
    _close([lc.parameters[n] for n in velocity.param_names], direct.lstsq(), 1e-8)
    pred = direct.X @ direct.lstsq()
    for p, sl in zip(lc.per_run, direct.sim.slices, strict=True):
        assert p.max_abs_error_N == pytest.approx(
            metrics.max_abs_error(pred[sl], direct.y[sl]), rel=1e-6)


def test_samples_are_read_once_per_run(nine_runs, monkeypatch):
    """A job with cross-validation and a compared model builds each run's statistics once:
    folds reuse the load case's, legacy is a sub-block of velocity's."""
    built = []
    original = stats_mod.RunStatistics.build_with_inputs.__func__

    def counting(cls, model, run, window_s):
        built.append((model.name, run.name))
        return original(cls, model, run, window_s)

    monkeypatch.setattr(stats_mod.RunStatistics, "build_with_inputs", classmethod(counting))
    # The primary's per-run scores predict from the designs kept from that pass: no simulator.
    simulators = []
    original_init = stats_mod.LoadCaseSimulator.__init__

    def init(self, model, runs, **kw):
        simulators.append(len(runs))
        original_init(self, model, runs, **kw)

    monkeypatch.setattr(stats_mod.LoadCaseSimulator, "__init__", init)
    report = fit_runs(nine_runs, FitOptions(compare=("legacy",), particles=12, iterations=15,
                                            restarts=1))
    assert sorted(built) == sorted(("velocity", r.name) for r in nine_runs)
    assert simulators == [1] * len(nine_runs)
    assert all(len(lc.cross_validation) == 3 for lc in report.load_cases)


def test_a_narrower_model_is_a_sub_block_only_when_its_columns_are_the_wider_ones(load_case_runs):
    velocity, legacy, two_mode = get_model("velocity"), get_model("legacy"), get_model("two-mode")
    assert stats_mod.column_map(legacy, velocity) == [1, 2, 3, 4, 5]
    assert stats_mod.column_map(velocity, legacy) is None
    assert stats_mod.column_map(velocity, two_mode) is None
    assert stats_mod.column_map(get_model("legacy", fz_source="load-transfer"), velocity) is None
    cache = stats_mod.StatisticsCache()
    cache.prefer(velocity)
    run = load_case_runs[0]
    sub = cache.run(legacy, run, WINDOW)
    own = stats_mod.RunStatistics.build(legacy, run, WINDOW)
    assert cache.passes == 1
    _close(sub.factor.T @ sub.factor, own.factor.T @ own.factor, 1e-12)
    _close(sub.abs_gram, own.abs_gram, 1e-12)
    _close(sub.total, own.total, 1e-12)


def test_timings_say_where_the_time_went(nine_runs):
    report = fit_runs(nine_runs[:3], FitOptions(compare=("legacy",), particles=12,
                                                iterations=15, restarts=1))
    lc = report.load_cases[0]
    for t in (lc.timings, report.timings):
        assert {"statistics", "swarms", "polish", "metrics", "cross_validation", "comparison",
                "other", "total"} <= set(t)
        assert all(v >= 0 for v in t.values())
        parts = sum(v for k, v in t.items() if k != "total")
        assert parts == pytest.approx(t["total"], rel=1e-6)
    assert report.timings["total"] == pytest.approx(report.elapsed_s)
    report.set_timing("reading", 0.5)
    report.set_timing("reading", 0.25)
    assert report.timings["total"] == pytest.approx(report.elapsed_s + 0.25)


def test_a_bad_window_names_the_run_and_stores_nothing(load_case_runs):
    from optim.result import FitInputError

    with pytest.raises(FitInputError, match="BR20060.*window"):
        fit_runs(load_case_runs, FitOptions(window_s=(100.0, 200.0)))
    plan_fit(load_case_runs, FitOptions())
