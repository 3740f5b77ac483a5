"""The hitch-model catalogue: parameters, options, bounds, and agreement with the plain reference."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from model.errors import RunFormatError
from model.hitch import (
    MODELS,
    LaggedModel,
    StepKernel,
    apply_response,
    get_model,
    lag_kernel_from_delay,
    second_order_foh_kernel,
    second_order_step_response,
)
from model.hitch_naive import naive_lag, naive_predict, synthetic_braking_run
from model.load_transfer import hitch_fz_N
from model.run import run_from_arrays
from model.simulate import LoadCaseSimulator
from model.vehicle import TABLE1, semitrailer_mass_kg

RTOL = 1e-9
FZ_SOURCES = ("measured", "load-transfer")
# Every catalogue model with each of its example option sets.
CONFIGS = [(name, opts) for name, cls in MODELS.items() for opts in cls.EXAMPLE_OPTIONS]


@pytest.fixture(scope="module")
def runs():
    """Braking-like runs at 40 Hz and 1 kHz; one with a semitrailer acceleration channel."""
    return [
        synthetic_braking_run("BR20080", speed_kmh=80, rate_hz=40, duration_s=12, seed=1),
        synthetic_braking_run("BR20060", speed_kmh=60, rate_hz=40, duration_s=9, seed=2,
                              trailer_accel=True),
        synthetic_braking_run("BR30100", payload_kg=30000, speed_kmh=100, rate_hz=1000,
                              duration_s=3, onset_s=0.5, seed=3),
    ]


def random_theta(model, runs, n, seed):
    lo, hi = model.default_bounds(runs)
    return lo + (hi - lo) * np.random.default_rng(seed).random((n, model.n_params))


def assert_rel_close(actual, expected, rtol=RTOL):
    scale = float(np.max(np.abs(expected)))
    assert actual.shape == expected.shape
    assert float(np.max(np.abs(actual - expected))) <= rtol * scale


def test_catalogue_names():
    assert {"velocity", "legacy", "two-mode", "lagged"} <= set(MODELS)
    with pytest.raises(KeyError, match="unknown hitch model 'nope'.*velocity"):
        get_model("nope")
    with pytest.raises(ValueError, match="two-mode"):
        get_model("two-mode", blend_width=1.0)
    with pytest.raises(ValueError, match="fz_source"):
        get_model("velocity", fz_source="guessed")
    with pytest.raises(ValueError, match="blend_width_mps2"):
        get_model("two-mode", blend_width_mps2=0.0)
    with pytest.raises(ValueError, match="base"):
        get_model("lagged", base="lagged")


def test_parameter_names_and_kinds():
    v = get_model("velocity")
    assert v.param_names == ("A21", "A22", "A23", "B24", "C25", "O_ff")
    assert v.is_linear and v.nonlinear_index.size == 0
    assert get_model("legacy").param_names == ("A22", "A23", "B24", "C25", "O_ff")

    tm = get_model("two-mode")
    assert tm.param_names[:6] == ("A21_brake", "A22_brake", "A23_brake", "B24_brake", "C25_brake",
                                  "O_ff_brake")
    assert tm.param_names[6:] == ("A21_tow", "A22_tow", "A23_tow", "B24_tow", "C25_tow", "O_ff_tow")
    assert tm.is_linear and tm.param_units[1] == "kg"

    lg = get_model("lagged", fz_source="load-transfer")
    assert lg.param_names == ("A21", "A22", "A23", "B24", "C25", "O_ff", "tau", "zeta", "K2")
    assert lg.param_units[-3:] == ("s", "1", "1")
    assert [q.name for q in lg.derived_quantities()] == ["wn"]
    assert lg.linear_index.tolist() == list(range(6))
    assert lg.nonlinear_index.tolist() == [6, 7, 8]
    assert not lg.is_linear

    lt = get_model("velocity", fz_source="load-transfer")
    assert lt.param_names[-1] == "K2" and lt.nonlinear_index.tolist() == [6]


@pytest.mark.parametrize("fz_source", FZ_SOURCES)
@pytest.mark.parametrize(("name", "opts"), CONFIGS)
def test_options_round_trip_through_json(name, opts, fz_source, runs):
    model = get_model(name, fz_source=fz_source, **opts)
    options = json.loads(json.dumps(model.options()))
    assert options["fz_source"] == fz_source
    again = get_model(name, **options)
    assert again.param_names == model.param_names
    assert again.options() == model.options()
    theta = random_theta(model, runs, 2, seed=5)
    np.testing.assert_array_equal(again.predict(theta, runs[0]), model.predict(theta, runs[0]))


def test_load_transfer_options():
    model = get_model("velocity", fz_source="load-transfer", vehicle={"B2_m": 6.0},
                      trailer_tare_kg=7000.0, grade_deg=2.0)
    assert model.vehicle.B2_m == 6.0 and model.vehicle.C2_m == TABLE1.C2_m
    assert model.options()["trailer_tare_kg"] == 7000.0
    with pytest.raises(ValueError, match="unknown vehicle parameter.*B9_m"):
        get_model("velocity", fz_source="load-transfer", vehicle={"B9_m": 1.0})


@pytest.mark.parametrize("fz_source", FZ_SOURCES)
@pytest.mark.parametrize(("name", "opts"), CONFIGS)
def test_vectorised_predict_equals_per_particle_reference(name, opts, fz_source, runs):
    model = get_model(name, fz_source=fz_source, **opts)
    theta = random_theta(model, runs, 4, seed=11)
    for run in runs:
        fast = model.predict(theta, run)
        slow = naive_predict(model, theta, run)
        assert fast.shape == (4, run.n_samples)
        assert_rel_close(fast, slow)


@pytest.mark.parametrize("fz_source", FZ_SOURCES)
@pytest.mark.parametrize(("name", "opts"), CONFIGS)
def test_prediction_is_design_times_linear_coefficients(name, opts, fz_source, runs):
    model = get_model(name, fz_source=fz_source, **opts)
    theta = random_theta(model, runs, 3, seed=7)
    lin = theta[:, model.linear_index]
    run = runs[1]
    if model.is_linear:
        X = model.design(run)
        assert X.shape == (run.n_samples, lin.shape[1])
        via_design = lin @ X.T
    else:
        X = model.design(run, theta[:, model.nonlinear_index])
        assert X.shape == (3, run.n_samples, lin.shape[1])
        via_design = np.einsum("psk,pk->ps", X, lin)
    assert_rel_close(via_design, model.predict(theta, run), rtol=1e-12)


def test_velocity_model_term_by_term(runs):
    run = runs[0]
    theta = np.array([[120.0, 12_000.0, -0.5, 0.2, 9_000.0, -3_000.0]])
    expected = (-120.0 * run.speed_mps - 12_000.0 * run.accel_mps2 - 0.5 * run.displacement_m
                - 0.2 * run.hitch_fz_N - 9_000.0 * run.brake_MPa + 3_000.0)
    np.testing.assert_allclose(get_model("velocity").predict(theta, run)[0], expected, rtol=1e-12)
    # legacy = velocity with A21 = 0
    legacy = get_model("legacy").predict(theta[:, 1:], run)
    np.testing.assert_allclose(legacy[0], expected + 120.0 * run.speed_mps, rtol=1e-12)


def test_two_mode_reduces_to_velocity_and_selects_the_braking_set(runs):
    run = runs[0]
    coef = np.array([100.0, 11_000.0, 0.3, 0.1, 8_000.0, 2_000.0])
    other = np.array([-50.0, 3_000.0, 0.0, -0.2, 0.0, -1_000.0])
    tm = get_model("two-mode", blend_width_mps2=0.05)
    same = tm.predict(np.concatenate([coef, coef])[None], run)
    np.testing.assert_allclose(same, get_model("velocity").predict(coef[None], run), rtol=1e-12)
    mixed = tm.predict(np.concatenate([coef, other])[None], run)[0]
    brake = get_model("velocity").predict(coef[None], run)[0]
    tow = get_model("velocity").predict(other[None], run)[0]
    hard = run.accel_mps2 < -1.0
    assert hard.sum() > 50
    np.testing.assert_allclose(mixed[hard], brake[hard], rtol=1e-6, atol=1e-6 * np.abs(brake).max())
    # at a = 0 exactly halfway
    w = 1.0 / (1.0 + np.exp(run.accel_mps2 / 0.05))
    np.testing.assert_allclose(mixed, w * brake + (1 - w) * tow, rtol=1e-10, atol=1e-8)


def test_load_transfer_fz_uses_tare_plus_payload_and_trailer_accel(runs):
    model = get_model("velocity", fz_source="load-transfer")
    # B24 = 1, everything else 0: the prediction is -F_zh(K2)
    theta = np.array([[0, 0, 0, 1.0, 0, 0, 1.3]])
    for run in runs:
        vehicle = TABLE1.with_semitrailer_mass(semitrailer_mass_kg(run.payload_kg))
        a_x2 = run.trailer_accel_mps2 if run.trailer_accel_mps2 is not None else run.accel_mps2
        expected = -hitch_fz_N(vehicle, a_x2, K2=1.3)
        np.testing.assert_allclose(model.predict(theta, run)[0], expected, rtol=1e-12)
        inp = model.prepare(run)
        assert inp.metadata["semitrailer_mass_kg"] == run.payload_kg + 8730.0
    assert model.prepare(runs[1]).metadata["a_x2_source"] == "trailer_accel"
    assert model.prepare(runs[0]).metadata["a_x2_source"] == "accel"
    # the computed F_zh at Table 1's K2 is close to the (synthetic) measured one
    inp = model.prepare(runs[0])
    assert np.sqrt(np.mean((inp.hitch_fz_N - runs[0].hitch_fz_N) ** 2)) < 5e3


def test_load_transfer_grade_lowers_the_static_hitch_load(runs):
    flat = get_model("velocity", fz_source="load-transfer").prepare(runs[0])
    uphill = get_model("velocity", fz_source="load-transfer", grade_deg=4.0).prepare(runs[0])
    m2g = (20000 + 8730) * 9.80665
    assert flat.metadata["static_hitch_fz_N"] == pytest.approx(m2g * 0.5221, rel=1e-12)
    expected = m2g / 10.0 * (5.221 * math.cos(math.radians(4)) - 0.835 * math.sin(math.radians(4)))
    assert uphill.metadata["static_hitch_fz_N"] == pytest.approx(expected, rel=1e-12)


def _run_without(channel, **kwargs):
    full = synthetic_braking_run("BR10060", speed_kmh=60, duration_s=4, seed=4)
    channels = {n: full.raw.data[:, j] for j, n in enumerate(full.raw.names) if n != channel}
    return run_from_arrays("custom", full.time_s, channels, **kwargs)


def test_missing_channels_are_named():
    run = _run_without("Fz_H", payload_kg=10000)
    with pytest.raises(RunFormatError, match="'Fz_H'.*hitch_fz"):
        get_model("velocity").prepare(run)
    # the load-transfer F_zh does not need the channel
    theta = np.zeros((1, 7))
    assert get_model("velocity", fz_source="load-transfer").predict(theta, run).shape == (1, run.n_samples)
    with pytest.raises(RunFormatError, match="'Pbk_Con'"):
        get_model("lagged").prepare(_run_without("Pbk_Con"))


def test_load_transfer_needs_a_payload():
    run = _run_without("Fz_H")  # name "custom": no BRmmsss to take the payload from
    assert run.payload_kg is None
    with pytest.raises(RunFormatError, match="custom.*payload"):
        get_model("two-mode", fz_source="load-transfer").prepare(run)


def test_theta_shape_is_checked(runs):
    model = get_model("lagged")
    with pytest.raises(ValueError, match="8 parameters"):
        model.predict(np.zeros((3, 6)), runs[0])
    with pytest.raises(ValueError, match="theta_nl"):
        model.design(runs[0])


@pytest.mark.parametrize("name", ["velocity", "two-mode", "lagged"])
def test_default_bounds_are_sign_free_and_scale_with_the_data(name, runs):
    model = get_model(name, fz_source="load-transfer")
    lo, hi = model.default_bounds(runs)
    lin, nl = model.linear_index, model.nonlinear_index
    np.testing.assert_array_equal(lo[lin], -hi[lin])
    assert np.all(hi[lin] > 0)
    assert np.all(lo[nl] < hi[nl])
    # ten times the hitch force: ten times the coefficient bounds, same nonlinear bounds
    scaled = []
    for r in runs:
        raw = r.raw
        data = raw.data.copy()
        data[:, raw.column("Fx_H")] *= 10.0
        scaled.append(run_from_arrays(r.name, r.time_s, dict(zip(raw.names, data.T, strict=True)),
                                      payload_kg=r.payload_kg, speed_kmh=r.speed_kmh))
    lo10, hi10 = model.default_bounds(scaled)
    np.testing.assert_allclose(hi10[lin], 10.0 * hi[lin], rtol=1e-12)
    np.testing.assert_allclose(hi10[nl], hi[nl])


def test_lag_bounds_start_at_no_lag_and_follow_the_run_length(runs):
    model = get_model("lagged")
    lo, hi = model.nonlinear_bounds(runs)
    shortest = min(float(r.time_s[-1] - r.time_s[0]) for r in runs)
    # the delay from exactly 0 (the static model inside the box) to a tenth of the shortest run
    assert lo[0] == 0.0
    assert hi[0] == pytest.approx(0.1 * shortest)
    assert 0 < lo[1] < 1 < hi[1]
    k2 = get_model("lagged", fz_source="load-transfer").nonlinear_bounds(runs)
    assert k2[0][-1] <= 0.95 <= k2[1][-1]


def test_lag_kernel_from_delay_is_the_foh_kernel_at_wn_2_zeta_over_tau():
    dt, n = 0.025, 300
    tau, zeta = np.array([0.0, 1e-4, 0.05, 0.4]), np.array([0.7, 0.3, 1.0, 1.8])
    K = lag_kernel_from_delay(tau, zeta, dt, n)
    assert np.all(K[0] == 1.0)  # no delay: exactly the identity
    np.testing.assert_array_equal(K[1:], second_order_foh_kernel(2 * zeta[1:] / tau[1:], zeta[1:],
                                                                 dt, n))
    # continuous at tau -> 0: a sub-sample delay's feedthrough is 1 - tau / dt
    assert K[1, 0] == pytest.approx(1.0 - 1e-4 / dt, rel=1e-6)
    with pytest.raises(ValueError, match="tau"):
        lag_kernel_from_delay([-0.1], [0.5], dt, n)
    with pytest.raises(ValueError, match="zeta"):
        lag_kernel_from_delay([0.1], [0.0], dt, n)
    # zeta is immaterial at tau = 0, even an unphysical one
    assert np.all(lag_kernel_from_delay([0.0], [0.0], dt, n) == 1.0)


@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.7, 1.0 - 1e-9, 1.0, 1.0 + 1e-9, 1.3, 4.0])
@pytest.mark.parametrize("wn_dt", [0.01, 0.4, 2.5, 40.0])
def test_closed_form_foh_kernel_equals_the_recursion(zeta, wn_dt):
    dt = 0.025
    n = 400
    wn = wn_dt / dt
    K = second_order_foh_kernel([wn], [zeta], dt, n)[0]
    assert 0.0 < K[0] < 1.0  # direct feedthrough, unlike a zero-order hold's S[0] = 0
    u = np.ones(n)
    u[0] = 0.0  # a unit step at sample 1 (a ramp over the first interval), from rest at 0
    y = naive_lag(u, wn, zeta, dt)
    assert y[0] == 0.0
    np.testing.assert_allclose(K[:-1], y[1:], rtol=0, atol=1e-12)


def _textbook_step_response(wn, zeta, t):
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2) (Ogata, Modern Control Eng.)."""
    t = np.asarray(t, dtype=np.float64)
    if zeta < 1.0:
        wd = wn * math.sqrt(1.0 - zeta**2)
        return 1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t)
                                               + zeta / math.sqrt(1.0 - zeta**2) * np.sin(wd * t))
    if zeta == 1.0:
        return 1.0 - np.exp(-wn * t) * (1.0 + wn * t)
    r = math.sqrt(zeta**2 - 1.0)
    s1, s2 = (zeta + r) * wn, (zeta - r) * wn
    return 1.0 + wn / (2.0 * r) * (np.exp(-s1 * t) / s1 - np.exp(-s2 * t) / s2)


@pytest.mark.parametrize(("wn", "zeta"), [(8.0, 0.3), (15.0, 1.0), (20.0, 1.6), (40.0, 0.7)])
def test_sampled_step_matches_the_continuous_step_response(wn, zeta):
    """A step in the 40 Hz samples, read with the first-order hold, is the input ramping over the
    interval before the step sample: to second order a step at the interval's midpoint. The
    discrete response (the mean of S over an interval) must match the continuous step response
    shifted by dt / 2 within the midpoint rule's error, dt^2 / 24 max|S''|, with
    max|S''| = wn^2 / sqrt(1 - zeta^2) underdamped and wn^2 otherwise."""
    dt, n, k0 = 0.025, 240, 40
    t = np.arange(n) * dt
    S = _textbook_step_response(wn, zeta, t)
    # the continuous step response itself (the zero-order-hold kernel)
    np.testing.assert_allclose(second_order_step_response([wn], [zeta], dt, n)[0], S,
                               rtol=0, atol=1e-12)
    kernel = get_model("lagged").response_kernel(np.array([[2.0 * zeta / wn, zeta]]), dt, n)
    u = np.where(np.arange(n) >= k0, 1.0, 0.0)[None, :]
    y = apply_response(u, kernel)[0]
    assert np.max(np.abs(y[:k0])) <= 1e-12  # causal: nothing before the input moves
    after = t[k0:] - t[k0] + 0.5 * dt
    expected = _textbook_step_response(wn, zeta, after)
    tol = dt**2 * wn**2 / 24.0 / math.sqrt(1.0 - zeta**2 if zeta < 1.0 else 1.0)
    err = float(np.max(np.abs(y[k0:] - expected)))
    assert err <= tol
    assert y[-1] == pytest.approx(1.0, abs=1e-3)
    # the zero-order hold (the old discretisation) is a whole sample late: it fails this test
    zoh = apply_response(u, second_order_step_response([wn], [zeta], dt, n))[0]
    assert float(np.max(np.abs(zoh[k0:] - expected))) > 3.0 * tol


@pytest.mark.parametrize("zeta", [0.2, 0.7])
def test_foh_is_exact_for_a_ramp(zeta):
    """The first-order hold is exact for inputs linear between samples: a sampled ramp gives the
    continuous ramp response (Ogata's closed form), to rounding."""
    dt, n, k0, wn = 0.025, 400, 20, 9.0
    t = np.arange(n) * dt
    u = np.clip(t - t[k0], 0.0, None)[None, :]
    y = apply_response(u, second_order_foh_kernel([wn], [zeta], dt, n))[0]
    tau = t[k0:] - t[k0]
    wd = wn * math.sqrt(1.0 - zeta**2)
    ramp = tau - 2.0 * zeta / wn + np.exp(-zeta * wn * tau) * (
        2.0 * zeta / wn * np.cos(wd * tau)
        + (2.0 * zeta**2 - 1.0) / (wn * math.sqrt(1.0 - zeta**2)) * np.sin(wd * tau))
    np.testing.assert_allclose(y[k0:], ramp, rtol=0, atol=1e-12 * float(np.max(u)))
    assert np.max(np.abs(y[:k0])) <= 1e-12  # causal: nothing before the input moves


@pytest.mark.parametrize("run_index", [0, 2])
def test_a_vanishing_lag_is_the_static_model(runs, run_index):
    """tau = 0 is the static model (whatever zeta), to the rounding of a matrix product (no FFT
    round trip), through the model, the simulator's shared kernels and the lagged design
    columns; a sub-sample delay is close to it.

    The first-order hold's feedthrough K[0] = 1 - tau / dt leaves a residual of about tau / dt of
    each sample's increment: 1e-4 at tau = 1e-4 dt."""
    run = runs[run_index]
    lagged, static = get_model("lagged"), get_model("velocity")
    lin = random_theta(static, runs, 1, seed=21)
    zetas = np.array([0.1, 0.7, 2.0])
    theta = np.column_stack([np.repeat(lin, 3, axis=0), np.zeros(3), zetas])
    y_static = static.predict(lin, run)[0]
    y_lagged = lagged.predict(theta, run)
    exact = 1e-13 * float(np.max(np.abs(y_static)))
    for y in y_lagged:
        np.testing.assert_allclose(y, y_static, rtol=0, atol=exact)
    cost_lagged = LoadCaseSimulator(lagged, [run]).residual_rms(theta)
    cost_static = LoadCaseSimulator(static, [run]).residual_rms(lin)[0]
    np.testing.assert_allclose(cost_lagged, np.full(3, cost_static), rtol=1e-13)
    np.testing.assert_array_equal(lagged.design(run, theta[:1, 6:])[0], static.design(run))
    # a mixed swarm: the lagging particle does not disturb the static one
    mixed = theta[:2].copy()
    mixed[1, 6] = 0.3
    y_mixed = lagged.predict(mixed, run)
    np.testing.assert_allclose(y_mixed[0], y_static, rtol=0, atol=exact)
    assert float(np.max(np.abs(y_mixed[1] - y_static))) > 0
    step = float(np.max(np.abs(np.diff(y_static))))
    assert step > 1e-3 * float(np.max(np.abs(y_static)))  # the runs do change between samples
    tiny = theta.copy()
    tiny[:, 6] = 1e-4 * run.dt_s
    for y in lagged.predict(tiny, run):
        assert float(np.max(np.abs(y - y_static))) <= 2e-4 * step


def test_lag_has_unit_dc_gain():
    dt, n = 0.025, 4000
    wn = np.array([0.8, 5.0, 30.0, 125.0, 500.0])
    zeta = np.array([0.7, 0.1, 1.0, 2.0, 0.3])
    K = second_order_foh_kernel(wn, zeta, dt, n)
    np.testing.assert_allclose(K[:, -1], 1.0, rtol=0, atol=1e-9)
    # a constant input passes unchanged and a step settles at the new level
    u = np.full((5, n), -45e3)
    np.testing.assert_allclose(apply_response(u, K), u, rtol=1e-12)
    u[:, 1000:] = 10e3
    np.testing.assert_allclose(apply_response(u, K)[:, -1], 10e3, rtol=1e-9)
    # the discrete transfer function at z = 1 from the kernel's impulse response
    g = np.diff(K, axis=1, prepend=0.0)
    np.testing.assert_allclose(g.sum(axis=1), 1.0, atol=1e-9)


def test_lag_starts_in_steady_state_and_overshoots_only_when_underdamped():
    n, dt = 4000, 1e-3
    kern = second_order_foh_kernel([20.0, 80.0], [0.4, 1.5], dt, n)
    u = np.full((2, n), -45e3)
    np.testing.assert_allclose(apply_response(u, kern), u, rtol=1e-12)
    u[:, 500:] = 10e3
    y = apply_response(u, kern)
    assert np.all(y[:, :500] == pytest.approx(-45e3, rel=1e-12))
    assert np.all(y[:, 500] > -45e3)  # the step sample already responds (first-order hold)
    assert y[0, -1] == pytest.approx(10e3, rel=1e-6)
    assert y[1, -1] == pytest.approx(10e3, rel=1e-6)
    # an underdamped lag overshoots, an overdamped one does not
    assert y[0].max() > 10e3 * 1.1
    assert y[1].max() <= 10e3 * (1 + 1e-9)


def test_lag_rejects_unphysical_parameters():
    for kernel in (second_order_step_response, second_order_foh_kernel):
        with pytest.raises(ValueError, match="wn"):
            kernel([0.0], [0.5], 0.01, 10)
        with pytest.raises(ValueError, match="zeta"):
            kernel([3.0], [-0.1], 0.01, 10)
        with pytest.raises(ValueError, match="same length"):
            kernel([3.0, 4.0], [0.5], 0.01, 10)


def test_lagged_is_a_lagged_velocity_model(runs):
    run = runs[0]
    # a braking-like force: -A22 a and -C25 S_br both pull F_xh negative as the brakes come on
    theta = np.array([[0.0, -12_000.0, 0.0, 0.0, 9_000.0, 0.0, 12.0, 0.6]])
    lagged = get_model("lagged").predict(theta, run)[0]
    static = get_model("velocity").predict(theta[:, :6], run)[0]
    assert lagged[0] == pytest.approx(static[0], rel=1e-12)
    # the lag delays the braking force: it trails the static model while the force builds up
    t = run.time_s - run.brake_onset_s
    rise = (t > 0.15) & (t < 0.4)
    assert np.all(np.diff(static[rise]) < 0)
    assert np.all(lagged[rise] > static[rise])
    assert isinstance(get_model("lagged"), LaggedModel)


def test_a_lag_is_never_evaluated_on_a_windowed_or_truncated_history(runs):
    model = get_model("lagged")
    theta = random_theta(model, runs, 2, seed=2)
    inp = model.prepare(runs[0])
    with pytest.raises(ValueError, match="whole run"):
        model.predict_inputs(theta, inp.windowed(runs[0].window(0.0, 5.0)))
    short = StepKernel(model.response_kernel(theta[:, 6:8], runs[0].dt_s, runs[0].n_samples - 1))
    with pytest.raises(ValueError, match="shorter than the run"):
        model.predict_inputs(theta, inp, kernel=short)
    # a longer kernel (a longer run of the same rate) gives the same result as the run's own
    long = StepKernel(model.response_kernel(theta[:, 6:8], runs[0].dt_s, runs[0].n_samples + 333))
    assert_rel_close(model.predict_inputs(theta, inp, kernel=long), model.predict(theta, runs[0]),
                     rtol=1e-12)
    static = get_model("velocity")
    mask = runs[0].window(0.0, 5.0)
    np.testing.assert_array_equal(
        static.predict_inputs(theta[:, :6], static.prepare(runs[0]).windowed(mask)),
        static.predict(theta[:, :6], runs[0])[:, mask])
