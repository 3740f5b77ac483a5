"""LoadCaseSimulator: whole-swarm evaluation against the per-particle reference, window, weights."""

from __future__ import annotations

import numpy as np
import pytest

from model.errors import RunFormatError
from model.hitch import MODELS, get_model
from model.hitch_naive import naive_predict, naive_residual_rms, synthetic_braking_run
from model.run import run_from_arrays
from model.simulate import LoadCaseSimulator

RTOL = 1e-9
WINDOW = (0.0, 9.0)
# Every catalogue model with its default options.
CONFIGS = [(name, {}) for name in MODELS]


@pytest.fixture(scope="module")
def load_case():
    """One 20 t load case: 60/80/100 km/h at 40 Hz (different lengths) plus a short 1 kHz run."""
    return [
        synthetic_braking_run("BR20060", speed_kmh=60, rate_hz=40, duration_s=10, seed=1),
        synthetic_braking_run("BR20080", speed_kmh=80, rate_hz=40, duration_s=12, seed=2,
                              trailer_accel=True),
        synthetic_braking_run("BR20100", speed_kmh=100, rate_hz=40, duration_s=12, seed=3),
        synthetic_braking_run("BR20090", speed_kmh=90, rate_hz=1000, duration_s=2.5,
                              onset_s=0.5, seed=4),
    ]


def random_theta(model, runs, n, seed):
    lo, hi = model.default_bounds(runs)
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, model.n_params))


@pytest.mark.parametrize("fz_source", ["measured", "load-transfer"])
@pytest.mark.parametrize(("name", "opts"), CONFIGS)
def test_swarm_equals_per_particle_reference(name, opts, fz_source, load_case):
    model = get_model(name, fz_source=fz_source, **opts)
    weights = {"BR20080": 2.0, "BR20090": 0.5}
    sim = LoadCaseSimulator(model, load_case, window_s=WINDOW, weights=weights)
    theta = random_theta(model, load_case, 5, seed=3)
    preds = sim.predict(theta)
    assert [p.shape for p in preds] == [(5, r.n_samples) for r in load_case]
    for pred, run in zip(preds, load_case, strict=True):
        slow = naive_predict(model, theta, run)
        assert np.max(np.abs(pred - slow)) <= RTOL * np.max(np.abs(slow))
    fast = sim.residual_rms(theta)
    slow = naive_residual_rms(model, theta, load_case, window_s=WINDOW, weights=weights)
    assert fast.shape == (5,)
    np.testing.assert_allclose(fast, slow, rtol=RTOL)


def test_stacked_target_weights_and_masks(load_case):
    weights = {"BR20060": 3.0}
    sim = LoadCaseSimulator(get_model("velocity"), load_case, window_s=(-0.5, 4.0), weights=weights)
    for run, mask, sl in zip(load_case, sim.masks, sim.slices, strict=True):
        t = run.time_s[mask] - run.brake_onset_s
        assert t.min() >= -0.5 - 1e-9 and t.max() <= 4.0 + 1e-9
        onset, end = run.brake_onset_s, run.time_s[-1]
        span = min(onset + 4.0, end) - max(onset - 0.5, 0.0)
        assert mask.sum() == pytest.approx(span / run.dt_s + 1, abs=1.5)
        np.testing.assert_array_equal(sim.y[sl], run.hitch_fx_N[mask])
        np.testing.assert_array_equal(sim.sample_weights[sl], 3.0 if run.name == "BR20060" else 1.0)
    assert sim.y.shape == (sim.n_windowed,) == sim.sample_weights.shape
    np.testing.assert_array_equal(sim.run_weights, [3.0, 1.0, 1.0, 1.0])
    assert sim.weight_sum == pytest.approx(float(np.sum(sim.sample_weights)))
    # the cost is the weighted RMS of the stacked residual
    theta = random_theta(sim.model, load_case, 3, seed=1)
    e = sim.residuals(theta)
    assert e.shape == (3, sim.n_windowed)
    expected = np.sqrt((e**2 * sim.sample_weights).sum(axis=1) / sim.sample_weights.sum())
    np.testing.assert_allclose(sim.residual_rms(theta), expected, rtol=1e-12)


def test_whole_runs_without_a_window(load_case):
    sim = LoadCaseSimulator(get_model("legacy"), load_case)
    assert sim.n_windowed == sum(r.n_samples for r in load_case)
    assert all(m.all() for m in sim.masks)


def test_weights_as_a_sequence_and_zero_weights(load_case):
    model = get_model("velocity")
    theta = random_theta(model, load_case, 4, seed=9)
    by_seq = LoadCaseSimulator(model, load_case, weights=[1.0, 0.0, 1.0, 1.0]).residual_rms(theta)
    dropped = LoadCaseSimulator(model, [load_case[0], *load_case[2:]]).residual_rms(theta)
    np.testing.assert_allclose(by_seq, dropped, rtol=1e-12)


@pytest.mark.parametrize("fz_source", ["measured", "load-transfer"])
@pytest.mark.parametrize(("name", "opts"), CONFIGS)
def test_design_stack_and_normal_equations(name, opts, fz_source, load_case):
    model = get_model(name, fz_source=fz_source, **opts)
    sim = LoadCaseSimulator(model, load_case, window_s=WINDOW, weights={"BR20100": 2.0})
    theta = random_theta(model, load_case, 3, seed=4)
    lin = theta[:, model.linear_index]
    theta_nl = None if model.is_linear else theta[:, model.nonlinear_index]
    X = sim.design_stack(theta_nl)
    k = model.linear_index.size
    if model.is_linear:
        assert X.shape == (sim.n_windowed, k)
        via = lin @ X.T
    else:
        assert X.shape == (3, sim.n_windowed, k)
        via = np.einsum("psk,pk->ps", X, lin)
    pred = sim.predict_windowed(theta)
    assert np.max(np.abs(via - pred)) <= 1e-12 * np.max(np.abs(pred))
    ne = sim.normal_equations(theta_nl)
    gram = np.broadcast_to(ne.gram, (3, k, k))
    moment = np.broadcast_to(ne.moment, (3, k))
    quad = (np.einsum("pk,pkl,pl->p", lin, gram, lin) - 2 * np.einsum("pk,pk->p", lin, moment)
            + ne.yy) / ne.weight_sum
    np.testing.assert_allclose(np.sqrt(quad), sim.residual_rms(theta), rtol=1e-6)


def test_least_squares_from_normal_equations_is_the_optimum(load_case):
    model = get_model("velocity")
    sim = LoadCaseSimulator(model, load_case, window_s=WINDOW)
    ne = sim.normal_equations()
    scale = np.sqrt(np.diag(ne.gram))
    best = np.linalg.solve(ne.gram / np.outer(scale, scale), ne.moment / scale) / scale
    cost = sim.residual_rms(best[None])[0]
    assert cost < 0.2 * np.sqrt(ne.yy / ne.weight_sum)
    rng = np.random.default_rng(0)
    around = best * (1.0 + 1e-3 * rng.standard_normal((50, best.size)))
    assert np.all(sim.residual_rms(around) >= cost * (1 - 1e-12))


def test_missing_channel_is_named(load_case):
    full = load_case[0]
    channels = {n: full.raw.data[:, j] for j, n in enumerate(full.raw.names) if n != "Fx_H"}
    no_fx = run_from_arrays("BR20070", full.time_s, channels)
    with pytest.raises(RunFormatError, match="BR20070.*'Fx_H'"):
        LoadCaseSimulator(get_model("velocity"), [load_case[1], no_fx])
    channels = {n: full.raw.data[:, j] for j, n in enumerate(full.raw.names) if n != "Vx"}
    no_speed = run_from_arrays("BR20070", full.time_s, channels)
    with pytest.raises(RunFormatError, match="'Vx'"):
        LoadCaseSimulator(get_model("lagged"), [no_speed])


def test_bad_requests(load_case):
    model = get_model("velocity")
    with pytest.raises(ValueError, match="at least one run"):
        LoadCaseSimulator(model, [])
    with pytest.raises(ValueError, match="BR20060.*window 20.0..30.0 s.*no samples"):
        LoadCaseSimulator(model, load_case, window_s=(20.0, 30.0))
    with pytest.raises(ValueError, match="unknown run.*'BR99999'"):
        LoadCaseSimulator(model, load_case, weights={"BR99999": 1.0})
    with pytest.raises(ValueError, match=">= 0.*BR20080"):
        LoadCaseSimulator(model, load_case, weights={"BR20080": -1.0})
    with pytest.raises(ValueError, match="all run weights are zero"):
        LoadCaseSimulator(model, load_case, weights=[0, 0, 0, 0])
    with pytest.raises(ValueError, match="3 weights for 4 runs"):
        LoadCaseSimulator(model, load_case, weights=[1, 1, 1])
    sim = LoadCaseSimulator(model, load_case)
    with pytest.raises(ValueError, match=r"\(n_particles, 6\)"):
        sim.residual_rms(np.zeros((2, 7)))
    with pytest.raises(ValueError, match="theta_nl"):
        LoadCaseSimulator(get_model("lagged"), load_case).design_stack()
