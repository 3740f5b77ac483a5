"""The closed loop's fast path (the models' loop form) against its generic per-step path, and the
models the generic path cannot run: lagged (against a direct simulation of the lag), a model across
payloads (against the base model per run), a model whose columns are not affine (the fallback).

Tolerances: for models affine in the states the two paths solve the same equations exactly (a
quadratic against Newton steps on a secant), so they agree to rounding; measured below 1e-12
relative, asserted at 1e-9. ``two-mode``: the generic path stops its Newton iteration at a
force-balance residual of 1e-6 m1 (about 4 mN), the fast path one step later at rounding, so they
differ by the generic path's own error: measured up to 1.4e-6 m/s in speed and 7e-6 of the largest
force (the stop position differs by ~1e-6 m, times A23), asserted at 2e-5 m/s and 5e-5.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.signal

from model.closed_loop import prepare_loop, replay_measured, simulate_loop
from model.hitch import MODELS, HitchModel, Parameter, get_model
from model.hitch.across_payload import AcrossPayloadModel
from model.hitch.velocity import VELOCITY_PARAMS, VELOCITY_ROLES, velocity_columns
from model.reference import simulate_braking
from model.run import G0, build_run, run_from_arrays

AFFINE_RTOL = 1e-9
TWO_MODE_SPEED_TOL_MPS = 2e-5
TWO_MODE_FORCE_RTOL = 5e-5
LSIM_RTOL = 1e-10  # measured 1.3e-14 of the largest static force


def _runs(cases, **kwargs):
    return [build_run(r) for r in simulate_braking(cases, **kwargs)]


@pytest.fixture(scope="module")
def runs_20t():
    return _runs([(20000.0, s) for s in (60.0, 80.0, 100.0)])


@pytest.fixture(scope="module")
def noisy_runs():
    return _runs([(10000.0, 60.0), (10000.0, 100.0)], noise=0.01, seed=5)


@pytest.fixture(scope="module")
def grade_runs():
    return _runs([(30000.0, 70.0), (30000.0, 90.0)], grade_deg=2.0)


@pytest.fixture(scope="module")
def mixed_rate_runs():
    """One load case sampled at 40 Hz and at 100 Hz (and so of different lengths)."""
    return (_runs([(20000.0, 60.0)], interval_s=0.025) + _runs([(20000.0, 90.0)], interval_s=0.01))


def _lstsq(model, runs, theta_nl=None):
    X = np.concatenate([model.design(r, theta_nl).reshape(r.n_samples, -1) for r in runs])
    y = np.concatenate([r.hitch_fx_N for r in runs])
    scale = np.sqrt(np.mean(X**2, axis=0))
    return np.linalg.lstsq(X / scale, y, rcond=None)[0] / scale


def _swarm(model, runs, P=5, seed=1, spread=0.05):
    """``P`` coefficient sets scattered about the equation-error optimum (no lag, K2 = 1)."""
    nl = None
    if model.nonlinear_index.size:
        nl = np.zeros((1, model.nonlinear_index.size))
        if model.n_dynamic:
            nl[0, :2] = [0.0, 0.7]
        if model.uses_load_transfer:
            nl[0, -1] = 1.0
    lin = _lstsq(model, runs, nl)
    rng = np.random.default_rng(seed)
    theta = np.zeros((P, model.n_params))
    theta[:, model.linear_index] = lin * (1.0 + spread * rng.standard_normal((P, lin.size)))
    if nl is not None:
        theta[:, model.nonlinear_index] = nl
    if model.uses_load_transfer:
        theta[:, -1] = rng.uniform(0.8, 1.2, P)
    return theta


def _assert_paths_agree(fast, generic, speed_tol=None, force_rtol=AFFINE_RTOL):
    np.testing.assert_array_equal(fast.reason, generic.reason)
    vmax = np.max(np.abs(generic.speed_mps))
    speed_tol = AFFINE_RTOL * vmax if speed_tol is None else speed_tol
    assert np.max(np.abs(fast.speed_mps - generic.speed_mps)) <= speed_tol
    xmax = np.max(np.abs(generic.displacement_m))
    assert np.max(np.abs(fast.displacement_m - generic.displacement_m)) <= max(
        force_rtol * xmax, speed_tol * 12.0)
    fmax = np.max(np.abs(generic.hitch_fx_N))
    assert np.max(np.abs(fast.hitch_fx_N - generic.hitch_fx_N)) <= force_rtol * fmax
    np.testing.assert_array_equal(np.isnan(fast.unstable_at_s), np.isnan(generic.unstable_at_s))


# ----------------------------------------------------------------------------- fast = generic

@pytest.mark.parametrize("runs_name", ["runs_20t", "noisy_runs", "grade_runs", "mixed_rate_runs"])
@pytest.mark.parametrize(("name", "options", "loop_options"), [
    ("velocity", {}, {}),
    ("legacy", {}, {}),
    ("velocity", {"fz_source": "load-transfer"}, {}),
    ("velocity", {}, {"rolling_resistance": True}),
])
def test_fast_path_equals_the_generic_path_for_affine_models(request, runs_name, name, options,
                                                             loop_options):
    runs = request.getfixturevalue(runs_name)
    grade = 2.0 if runs_name == "grade_runs" else 0.0
    model = get_model(name, grade_deg=grade, **options)
    theta = _swarm(model, runs)
    inp = prepare_loop(runs, model, **loop_options)
    fast = simulate_loop(inp, model, theta)
    generic = simulate_loop(inp, model, theta, method="generic")
    assert fast.stable.all()
    _assert_paths_agree(fast, generic)
    assert np.max(fast.max_residual_N) < 1e-6 * inp.mass_kg


@pytest.mark.parametrize("runs_name", ["runs_20t", "noisy_runs", "mixed_rate_runs"])
def test_fast_path_equals_the_generic_path_for_two_mode(request, runs_name):
    runs = request.getfixturevalue(runs_name)
    model = get_model("two-mode")
    theta = _swarm(model, runs, P=4)
    inp = prepare_loop(runs, model)
    fast = simulate_loop(inp, model, theta)
    generic = simulate_loop(inp, model, theta, method="generic")
    _assert_paths_agree(fast, generic, speed_tol=TWO_MODE_SPEED_TOL_MPS,
                        force_rtol=TWO_MODE_FORCE_RTOL)
    # the fast path converges further: it stops at a residual of 1e-8 m1 (the generic at 1e-6)
    assert np.max(fast.max_residual_N[fast.stable]) < 1e-7 * inp.mass_kg


def test_unstable_particles_are_flagged_alike_on_both_paths(runs_20t):
    model = get_model("velocity")
    good = _lstsq(model, runs_20t)
    names = list(model.param_names)
    theta = np.tile(good, (4, 1))
    theta[1, names.index("A23")] = -2e6
    theta[2, names.index("A22")] = 2.0 * 4404.0
    theta[3, names.index("A21")] = -5e6
    inp = prepare_loop(runs_20t, model)
    fast = simulate_loop(inp, model, theta)
    generic = simulate_loop(inp, model, theta, method="generic")
    np.testing.assert_array_equal(fast.reason, generic.reason)
    np.testing.assert_allclose(fast.unstable_at_s, generic.unstable_at_s)
    assert {fast.reason_text(1, i) for i in range(3)} == {"diverged"}
    assert {fast.reason_text(2, i) for i in range(3)} == {"no mass"}
    assert fast.stable[0].all() and not fast.stable[3].any()
    for arr in (fast.speed_mps, fast.displacement_m, fast.accel_mps2, fast.hitch_fx_N):
        assert np.all(np.isfinite(arr))
    # the stable particle alike to rounding (a diverging one amplifies rounding until frozen)
    np.testing.assert_allclose(fast.speed_mps[0], generic.speed_mps[0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(fast.hitch_fx_N[0], generic.hitch_fx_N[0], rtol=1e-9, atol=1e-6)


def test_replay_fast_equals_generic(noisy_runs):
    fast = replay_measured(noisy_runs)
    generic = replay_measured(noisy_runs, method="generic")
    _assert_paths_agree(fast, generic)


# ----------------------------------------------------------------------------- swarm = one by one

@pytest.mark.parametrize(("name", "options"), [
    ("velocity", {}), ("two-mode", {}), ("lagged", {}), ("lagged", {"base": "two-mode"}),
    ("lagged", {"fz_source": "load-transfer"}),
])
def test_fast_swarm_equals_particle_by_particle(runs_20t, name, options):
    model = get_model(name, **options)
    theta = _swarm(model, runs_20t, P=5)
    if model.n_dynamic:
        theta[:, model.nonlinear_index[:2]] = [[0.0, 0.7], [0.05, 0.3], [0.2, 0.7], [0.4, 1.5],
                                               [1.0, 1.0]]
    inp = prepare_loop(runs_20t, model)
    swarm = simulate_loop(inp, model, theta)
    for p in range(theta.shape[0]):
        one = simulate_loop(inp, model, theta[p:p + 1])
        np.testing.assert_allclose(swarm.speed_mps[p], one.speed_mps[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(swarm.hitch_fx_N[p], one.hitch_fx_N[0], rtol=1e-12, atol=1e-6)
        np.testing.assert_array_equal(swarm.reason[p], one.reason[0])


# ----------------------------------------------------------------------------- lagged

def _loop_run(run, res, p, i):
    """The loop's own trajectory as a run (its displacement the loop's, not re-integrated)."""
    loop = run_from_arrays(run.name, run.time_s, {
        "Vx": res.speed_mps[p, i] * 3.6, "Ax": res.accel_mps2[p, i] / G0,
        "Fx_H": res.hitch_fx_N[p, i], "Fz_H": run.hitch_fz_N, "Pbk_Con": run.brake_MPa},
        payload_kg=run.payload_kg)
    return dataclasses.replace(loop, displacement_m=res.displacement_m[p, i].copy())


@pytest.mark.parametrize("base", ["velocity", "two-mode"])
def test_lagged_in_the_loop_is_the_continuous_lag_of_the_loops_static_force(runs_20t, base):
    model = get_model("lagged", base=base)
    static = get_model(base)
    lin = _lstsq(static, runs_20t)
    lags = [(0.05, 0.7), (0.2, 0.3), (0.4, 1.5)]
    theta = np.zeros((len(lags), model.n_params))
    theta[:, model.linear_index] = lin
    theta[:, model.nonlinear_index] = lags
    res = simulate_loop(prepare_loop(runs_20t, model), model, theta)
    assert res.stable.all()
    for p, (tau, zeta) in enumerate(lags):
        wn = 2.0 * zeta / tau
        lag = scipy.signal.lti([wn * wn], [1.0, 2.0 * zeta * wn, wn * wn])
        for i, run in enumerate(runs_20t):
            u = static.predict(lin[None], _loop_run(run, res, p, i))[0]
            # lsim interpolates its input linearly between samples: the lag's own hold
            _, y, _ = scipy.signal.lsim(lag, u - u[0], run.time_s - run.time_s[0])
            err = np.max(np.abs(y + u[0] - res.hitch_fx_N[p, i]))
            assert err < LSIM_RTOL * np.max(np.abs(u)), (p, i, err)
    # the lag changes the loop: a slow lag moves the motion off the static model's
    base_res = simulate_loop(prepare_loop(runs_20t, static), static, lin[None])
    assert np.max(np.abs(res.speed_mps[2] - base_res.speed_mps[0])) > 0.01


def test_lagged_at_zero_delay_is_its_base_in_the_loop(runs_20t):
    model = get_model("lagged")
    static = get_model("velocity")
    lin = _lstsq(static, runs_20t)
    theta = np.concatenate([lin, [0.0, 0.7]])[None]
    lagged = simulate_loop(prepare_loop(runs_20t, model), model, theta)
    base = simulate_loop(prepare_loop(runs_20t, static), static, lin[None])
    np.testing.assert_array_equal(lagged.speed_mps, base.speed_mps)
    np.testing.assert_array_equal(lagged.hitch_fx_N, base.hitch_fx_N)


# ----------------------------------------------------------------------------- every model

def _catalogue():
    out = []
    for name, cls in sorted(MODELS.items()):
        for opts in cls.EXAMPLE_OPTIONS:
            for fz in ("measured", "load-transfer"):
                out.append((name, {**opts, "fz_source": fz}))
    return out


@pytest.mark.parametrize(("name", "options"), _catalogue())
def test_every_catalogue_model_runs_in_the_loop(runs_20t, name, options):
    model = get_model(name, **options)
    theta = _swarm(model, runs_20t, P=3, spread=0.02)
    if model.n_dynamic:
        theta[:, model.nonlinear_index[:2]] = [0.1, 0.7]
    inp = prepare_loop(runs_20t, model)
    res = simulate_loop(inp, model, theta)
    for arr in (res.speed_mps, res.displacement_m, res.accel_mps2, res.hitch_fx_N):
        assert np.all(np.isfinite(arr))
    if not model.n_dynamic and "blend_width_mps2" not in options:
        # (where a wide blend folds the balance the paths may part: the generic one flags a
        # Newton path that met dr/da <= 0, the fast one keeps the root it found)
        generic = simulate_loop(inp, model, theta, method="generic")
        np.testing.assert_array_equal(res.reason, generic.reason)
    if not model.uses_load_transfer and "blend_width_mps2" not in options:
        # near the least-squares coefficients the loop tracks the recorded force. Not asserted
        # for the load-transfer F_zh (the fit computes it from the semitrailer's recorded
        # acceleration, the loop from the tractor's own) nor for a wide blend: braking runs
        # barely identify its towing set, whose optimum takes away more than the tractor's
        # inertia at a = 0 ("no mass" on both paths, a property of those coefficients).
        assert res.stable.all(), [res.reason_text(p, i) for p in range(3) for i in range(3)]
        err = res.hitch_fx_N - inp.signals["hitch_fx"][None]
        assert np.sqrt(np.mean(err**2)) < 0.4 * np.sqrt(np.mean(inp.signals["hitch_fx"] ** 2))


def test_a_model_across_payloads_is_its_base_at_each_runs_coefficients():
    runs = _runs([(10000.0, 80.0), (20000.0, 80.0), (30000.0, 60.0)])
    base = get_model("velocity")
    model = AcrossPayloadModel(base)
    rng = np.random.default_rng(2)
    lin = _lstsq(model, runs)
    theta = lin * (1.0 + 0.02 * rng.standard_normal((3, lin.size)))
    res = simulate_loop(prepare_loop(runs, model), model, theta)
    assert res.stable.all()
    for i, run in enumerate(runs):
        m2 = model.semitrailer_mass_kg(run)
        at = np.array([[model.coefficients_at(t, m2)[n] for n in base.param_names] for t in theta])
        one = simulate_loop(prepare_loop([run], base), base, at, method="generic")
        np.testing.assert_allclose(res.speed_mps[:, i], one.speed_mps[:, 0], rtol=1e-9,
                                   atol=1e-9)
        np.testing.assert_allclose(res.hitch_fx_N[:, i], one.hitch_fx_N[:, 0], rtol=1e-9,
                                   atol=1e-4)
    with pytest.raises(ValueError, match="run-dependent coefficients"):
        simulate_loop(prepare_loop(runs, base), model, theta)


class _SpeedAccel(HitchModel):
    """Eq. 5 plus ``-A26 v a``: columns not affine in the states."""

    name = "speed-accel-loop-test"

    def _linear_parameters(self):
        return (*VELOCITY_PARAMS, Parameter("A26", "kg s/m", "speed-acceleration coefficient"))

    def _column_roles(self):
        return VELOCITY_ROLES

    def _columns(self, signals, fz_N):
        return np.column_stack([velocity_columns(signals, fz_N),
                                -signals["speed"] * signals["accel"]])


class _SoftBrake(HitchModel):
    """Eq. 5 with a saturating brake term: a static nonlinear parameter inside the columns."""

    name = "soft-brake-loop-test"

    def _linear_parameters(self):
        return VELOCITY_PARAMS

    def _column_roles(self):
        return VELOCITY_ROLES

    def _static_nonlinear_parameters(self):
        return (Parameter("s0", "MPa", "brake saturation", linear=False),)


def test_columns_that_are_not_affine_fall_back_to_the_generic_path(runs_20t):
    model = _SpeedAccel()
    theta = np.concatenate([_lstsq(get_model("velocity"), runs_20t), [10.0]])[None]
    inp = prepare_loop(runs_20t, model)
    fast = simulate_loop(inp, model, theta)
    generic = simulate_loop(inp, model, theta, method="generic")
    np.testing.assert_array_equal(fast.speed_mps, generic.speed_mps)
    assert fast.stable.all()


class _BrakeSpeed(HitchModel):
    """Eq. 5 plus ``-A26 S_br v``: affine in the states, but the speed's multiplier changes from
    sample to sample (the brake signal), so its unit-state table is not one constant row."""

    name = "brake-speed-loop-test"

    def _linear_parameters(self):
        return (*VELOCITY_PARAMS, Parameter("A26", "N s/(m MPa)", "brake-speed coefficient"))

    def _column_roles(self):
        return VELOCITY_ROLES

    def _columns(self, signals, fz_N):
        return np.column_stack([velocity_columns(signals, fz_N),
                                -signals["brake"] * signals["speed"]])


def test_a_state_multiplier_that_varies_over_the_samples_is_kept_per_sample(runs_20t):
    from model.closed_loop import _tables_for

    model = _BrakeSpeed()
    theta = np.concatenate([_lstsq(get_model("velocity"), runs_20t), [50.0]])[None]
    theta = theta * (1.0 + 0.02 * np.random.default_rng(3).standard_normal((4, theta.shape[1])))
    inp = prepare_loop(runs_20t, model)
    fast = simulate_loop(inp, model, theta)
    tables = _tables_for(model, model.loop_form(), inp)
    assert tables.affine and tables.unit["speed"].shape == tables.base.shape
    assert tables.unit["accel"].shape[:2] == (1, 1)  # constant: one row
    _assert_paths_agree(fast, simulate_loop(inp, model, theta, method="generic"))
    # and the brake-speed term is in the loop: without it the loop differs
    plain = get_model("velocity")
    other = simulate_loop(prepare_loop(runs_20t, plain), plain, theta[:, :-1])
    assert np.max(np.abs(other.hitch_fx_N - fast.hitch_fx_N)) > 1.0


def test_static_nonlinear_parameters_and_unknown_methods_are_refused(runs_20t):
    with pytest.raises(ValueError, match="static nonlinear parameters.*s0"):
        prepare_loop(runs_20t, _SoftBrake())
    model = get_model("velocity")
    with pytest.raises(ValueError, match="method"):
        simulate_loop(prepare_loop(runs_20t, model), model, _swarm(model, runs_20t),
                      method="exact")
    lagged = get_model("lagged")
    with pytest.raises(ValueError, match="generic per-step"):
        simulate_loop(prepare_loop(runs_20t, lagged), lagged, _swarm(lagged, runs_20t, P=1),
                      method="generic")


def test_a_lagged_model_across_payloads_carries_its_lag_in_the_loop():
    runs = _runs([(10000.0, 80.0), (30000.0, 60.0)])
    lagged = get_model("lagged")
    model = AcrossPayloadModel(lagged)
    lin = _lstsq(AcrossPayloadModel(get_model("velocity")), runs)
    theta = np.concatenate([lin, [0.2, 0.7]])[None]
    res = simulate_loop(prepare_loop(runs, model), model, theta)
    assert res.stable.all()
    for i, run in enumerate(runs):
        at = model.coefficients_at(theta[0], model.semitrailer_mass_kg(run))
        one = simulate_loop(prepare_loop([run], lagged), lagged,
                            np.array([[at[n] for n in lagged.param_names]]))
        np.testing.assert_allclose(res.speed_mps[0, i], one.speed_mps[0, 0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(res.hitch_fx_N[0, i], one.hitch_fx_N[0, 0], rtol=1e-9,
                                   atol=1e-4)


def test_inputs_prepared_for_another_model_are_refused_and_set_ups_kept_apart(runs_20t):
    legacy = get_model("legacy")
    inp = prepare_loop(runs_20t, legacy)
    # inputs without what the model reads (here the replay's: no F_zh, no brake) are refused
    bare = replay_measured(runs_20t).inputs
    with pytest.raises(ValueError, match="prepared for another"):
        simulate_loop(bare, legacy, _swarm(legacy, runs_20t, P=1))
    # two models on one set of inputs: each its own set-up
    velocity = get_model("velocity")
    both = prepare_loop(runs_20t, velocity)
    a = simulate_loop(both, legacy, _swarm(legacy, runs_20t, P=1))
    b = simulate_loop(inp, legacy, _swarm(legacy, runs_20t, P=1))
    np.testing.assert_array_equal(a.speed_mps, b.speed_mps)
    across_v = AcrossPayloadModel(velocity)
    across_l = AcrossPayloadModel(legacy)
    mixed = _runs([(10000.0, 80.0), (30000.0, 60.0)])
    inp_v = prepare_loop(mixed, across_v)
    simulate_loop(inp_v, across_v, _swarm(across_v, mixed, P=1))
    assert len(inp_v._cache) == 1
    prepare_loop(mixed, across_l)
    with pytest.raises(ValueError, match="prepared for another model"):
        # another model's coefficient maps do not fit: refused, not silently reused
        simulate_loop(inp_v, across_l, _swarm(across_l, mixed, P=1))
