"""The closed-loop tractor simulator, the tyre-force channels it reads, and their consistency.

The tolerances were measured first (``python -m bench.bench_loop --consistency`` prints the same
figures) and are set a little above what the runs show, so that a real change of the loop trips
them: see docs/closed-loop.md.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.closed_loop import REASONS, prepare_loop, replay_measured, simulate_loop
from model.errors import RunFormatError
from model.formats import read_run
from model.hitch import get_model
from model.reference import CHANNELS, _add_noise, simulate_braking
from model.run import G0, build_run, run_from_arrays

# Measured on the nine reference runs at 40 Hz (python -m bench.bench_loop --consistency):
# until the recorded stop the loop's speed is within 0.0084 m/s of the record and its displacement
# within 0.035 m (at 1 kHz: 0.0033 m/s, 0.014 m). Over the whole run the speed differs by up to
# 0.25 m/s: after the stop the record rocks back on its tyres' carcass springs (to -0.13 m/s)
# while the loop holds the tractor at rest (speed and displacement); the displacement stays within
# 0.035 m (at 1 kHz 0.044 m over the whole run: the record's rock-back, which the loop holds off).
SPEED_TOL_MPS = 0.02
WHOLE_RUN_SPEED_TOL_MPS = 0.3
DISPLACEMENT_TOL_M = 0.06
# Noise 0.01 (of each channel's standard deviation): against the noise-free run the loop's speed is
# within 0.25 m/s and its displacement within 0.63 m (mostly the noisy initial speed, integrated
# over the run); against the noisy record the speed error's RMS is at most 1.4 times the speed
# channel's own noise.
NOISY_SPEED_TOL_MPS = 0.35
NOISY_DISPLACEMENT_TOL_M = 0.9
NOISY_RMS_OVER_NOISE = 2.0


def _runs(raws):
    return [build_run(r) for r in raws]


@pytest.fixture(scope="module")
def reference_runs(reference_dir):
    return [read_run(p) for p in sorted(reference_dir.glob("BR*.csv"))]


NOISY_CASES = [(pl, sp) for pl in (10000.0, 30000.0) for sp in (60.0, 100.0)]


@pytest.fixture(scope="module")
def noisy_runs():
    return _runs(simulate_braking(NOISY_CASES, noise=0.01, seed=3))


@pytest.fixture(scope="module")
def noise_free_runs():
    return _runs(simulate_braking(NOISY_CASES))


def _load_case(runs, payload_kg):
    return [r for r in runs if r.payload_kg == payload_kg]


def _lstsq(model, runs):
    """The equation-error optimum of a linear model over ``runs`` (scaled least squares)."""
    X = np.concatenate([model.design(r) for r in runs])
    y = np.concatenate([r.hitch_fx_N for r in runs])
    scale = np.sqrt(np.mean(X**2, axis=0))
    coef, *_ = np.linalg.lstsq(X / scale, y, rcond=None)
    return coef / scale


# ----------------------------------------------------------------------------- tyre-force channels

def test_reference_writes_per_wheel_tyre_forces_that_sum_to_the_axles(reference_runs):
    names = [c[0] for c in CHANNELS]
    for wheel in ("Fx_L1", "Fx_R1", "Fx_L2", "Fx_R2", "Fx_L3", "Fx_R3"):
        assert wheel in names
    for run in reference_runs:
        for axle in (1, 2, 3):
            left, _ = run.raw_si(f"Fx_L{axle}")
            right, _ = run.raw_si(f"Fx_R{axle}")
            total, _ = run.raw_si(f"Fx_A{axle}")
            np.testing.assert_allclose(left + right, total, rtol=1e-9, atol=1e-6)
        # the tyre_fx role is the tractor's two axles, never the semitrailer's
        np.testing.assert_allclose(run.tyre_fx_N, run.raw_si("Fx_A1")[0] + run.raw_si("Fx_A2")[0],
                                   rtol=1e-9, atol=1e-6)
        assert run.channels["tyre_fx"] == "Fx_L1+Fx_R1+Fx_L2+Fx_R2"


def test_new_channels_leave_the_noise_of_the_earlier_ones_as_it_was():
    raw = simulate_braking([(20000.0, 80.0)])[0]
    names = raw.names
    first = len(names) - 6
    case = type("Case", (), {"payload_kg": 20000.0, "speed_kmh": 80.0})()
    with_new = _add_noise(raw.data, names, 0.02, 5, case)
    without = _add_noise(raw.data[:, :first], names[:first], 0.02, 5, case)
    np.testing.assert_array_equal(with_new[:, :first], without)
    assert not np.array_equal(with_new[:, first:], raw.data[:, first:])


def _arrays_run(channels, **kwargs):
    t = np.arange(20) * 0.025
    base = {"Vx": np.full(20, 60.0), "Fx_H": np.full(20, -1e4), "Fz_H": np.full(20, 1.5e5),
            "Pbk_Con": np.zeros(20)}
    base.update({k: np.full(20, v) for k, v in channels.items()})
    return run_from_arrays("r", t, base, **kwargs)


def test_tyre_fx_counts_duals_where_a_wheel_has_no_channel_and_never_unit_two():
    run = _arrays_run({"Fx_L1": 1.0, "Fx_R1": 2.0, "Fx_L2i": 10.0, "Fx_L2o": 20.0, "Fx_R2": 40.0,
                       "Fx_R2i": 1e6, "Fx_R2o": 1e6, "Fx_L3": 1e9, "Fx_R3": 1e9})
    np.testing.assert_array_equal(run.tyre_fx_N, np.full(20, 73.0))
    assert run.channels["tyre_fx"] == "Fx_L1+Fx_R1+Fx_L2i+Fx_L2o+Fx_R2"


def test_tyre_fx_falls_back_to_axle_channels_and_is_optional():
    run = _arrays_run({"Fx_A1": -5.0, "Fx_L2": 1.0, "Fx_R2": 2.0, "Fx_A3": 1e9})
    np.testing.assert_array_equal(run.tyre_fx_N, np.full(20, -2.0))
    bare = _arrays_run({"Fx_L1": 1.0})  # no tractor axle 2: no role, the run still reads
    assert bare.tyre_fx_N is None and "tyre_fx" not in bare.channels
    with pytest.raises(RunFormatError, match="Fx_L1.*tyre_fx"):
        bare.require("tyre_fx")


def test_tyre_fx_channel_map_names_the_channels_to_sum():
    run = _arrays_run({"Fx_L1": 1.0, "Fx_R1": 2.0, "Fx_L2": 4.0, "Fx_R2": 8.0, "Fx_L3": 16.0},
                      channel_map={"tyre_fx": "Fx_L1 + Fx_L3"})
    np.testing.assert_array_equal(run.tyre_fx_N, np.full(20, 17.0))
    with pytest.raises(RunFormatError, match="'Fx_L9' named for tyre_fx"):
        _arrays_run({"Fx_L1": 1.0}, channel_map={"tyre_fx": "Fx_L1+Fx_L9"})


# ----------------------------------------------------------------------------- consistency

def _stop_index(run):
    moving_done = (run.time_s > run.brake_onset_s) & (run.speed_mps <= 0)
    return int(np.argmax(moving_done)) if moving_done.any() else run.n_samples


def _replay_errors(runs, truth=None):
    """Largest speed error until the stop, over the whole run, and displacement error."""
    res = replay_measured(runs)
    truth = truth or runs
    dv_moving = dv = dx = 0.0
    for i, run in enumerate(truth):
        ev = np.abs(res.speed_mps[0, i, : run.n_samples] - run.speed_mps)
        dv_moving = max(dv_moving, float(ev[: _stop_index(run)].max()))
        dv = max(dv, float(ev.max()))
        dx = max(dx, float(np.max(np.abs(res.displacement_m[0, i, : run.n_samples]
                                          - run.displacement_m))))
    return res, dv_moving, dv, dx


def test_measured_hitch_force_reproduces_the_recorded_motion(reference_runs):
    res, dv_moving, dv, dx = _replay_errors(reference_runs)
    assert res.stable.all()
    assert dv_moving < SPEED_TOL_MPS, dv_moving
    assert dv < WHOLE_RUN_SPEED_TOL_MPS, dv
    assert dx < DISPLACEMENT_TOL_M, dx
    # every run stops and stays stopped
    assert np.all(res.speed_mps[0, :, -1] == 0.0)


def test_measured_hitch_force_reproduces_noisy_runs(noisy_runs, noise_free_runs):
    res, _, dv, dx = _replay_errors(noisy_runs, truth=noise_free_runs)
    assert res.stable.all()
    assert dv < NOISY_SPEED_TOL_MPS, dv
    assert dx < NOISY_DISPLACEMENT_TOL_M, dx
    for i, (noisy, clean) in enumerate(zip(noisy_runs, noise_free_runs, strict=True)):
        rms = np.sqrt(np.mean((res.speed_mps[0, i] - noisy.speed_mps) ** 2))
        assert rms < NOISY_RMS_OVER_NOISE * np.std(noisy.speed_mps - clean.speed_mps)


def test_rolling_resistance_on_tyre_channels_counts_it_twice(reference_runs):
    """The tyre channels carry the rolling resistance already: adding it moves the loop off."""
    res = replay_measured(reference_runs, rolling_resistance=True)
    dv_rr = max(float(np.max(np.abs(res.speed_mps[0, i, : _stop_index(r)]
                                    - r.speed_mps[: _stop_index(r)])))
                for i, r in enumerate(reference_runs))
    assert dv_rr > 3 * SPEED_TOL_MPS


# ----------------------------------------------------------------------------- models in the loop

@pytest.mark.parametrize(("name", "options"), [
    ("velocity", {}),
    ("velocity", {"fz_source": "load-transfer"}),
    ("two-mode", {}),
    ("legacy", {}),
])
def test_vectorised_loop_equals_particle_by_particle(reference_runs, name, options):
    model = get_model(name, **options)
    runs = _load_case(reference_runs, 20000.0)
    lin = _lstsq(model.__class__(**{k: v for k, v in options.items() if k != "fz_source"}), runs) \
        if model.uses_load_transfer else _lstsq(model, runs)
    theta = np.zeros((5, model.n_params))
    rng = np.random.default_rng(1)
    theta[:, model.linear_index] = lin * (1.0 + 0.05 * rng.standard_normal((5, lin.size)))
    if model.uses_load_transfer:
        theta[:, model.nonlinear_index] = rng.uniform(0.5, 1.5, (5, 1))
    inp = prepare_loop(runs, model)
    swarm = simulate_loop(inp, model, theta)
    for p in range(5):
        one = simulate_loop(inp, model, theta[p:p + 1])
        np.testing.assert_allclose(swarm.speed_mps[p], one.speed_mps[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(swarm.hitch_fx_N[p], one.hitch_fx_N[0], rtol=1e-12, atol=1e-6)
        np.testing.assert_array_equal(swarm.stable[p], one.stable[0])


@pytest.mark.parametrize("name", ["velocity", "two-mode"])
def test_loop_force_is_the_model_on_the_loop_motion_and_balances_the_tractor(reference_runs, name):
    """The loop's F_xh equals the model's own prediction on the loop's trajectory (public API),
    and the tractor's force balance holds at every sample."""
    model = get_model(name)
    runs = _load_case(reference_runs, 30000.0)
    theta = _lstsq(model, runs)[None, :]
    inp = prepare_loop(runs, model)
    res = simulate_loop(inp, model, theta)
    assert res.stable.all(), [res.reason_text(0, i) for i in range(len(runs))]
    for i, run in enumerate(runs):
        v, a = res.speed_mps[0, i], res.accel_mps2[0, i]
        moving = v > 0
        loop_run = run_from_arrays(run.name, run.time_s, {
            "Vx": v * 3.6, "Ax": a / G0, "Fx_H": res.hitch_fx_N[0, i], "Fz_H": run.hitch_fz_N,
            "Pbk_Con": run.brake_MPa})
        # the displacement of that run is the trapezoid of the loop's speed: the loop's own (up
        # to the stop, which the loop places between samples)
        stop = int(np.argmax(~moving))
        np.testing.assert_allclose(loop_run.displacement_m[:stop], res.displacement_m[0, i, :stop],
                                   atol=1e-6)
        predicted = model.predict(theta, loop_run)[0]
        np.testing.assert_allclose(res.hitch_fx_N[0, i][moving], predicted[moving], rtol=1e-9,
                                   atol=1e-3)
        drag = inp.drag_coef * v * np.abs(v)
        balance = inp.mass_kg * a - (inp.tyre_fx_N[i] - drag - res.hitch_fx_N[0, i])
        assert np.max(np.abs(balance[moving])) < 1e-3 * inp.mass_kg
    # the fitted coefficients track the recorded force in the loop too
    err = res.hitch_fx_N[0] - inp.signals["hitch_fx"]
    assert np.sqrt(np.mean(err**2)) < 0.25 * np.sqrt(np.mean(inp.signals["hitch_fx"] ** 2))


def test_unstable_coefficients_are_flagged_per_particle(reference_runs):
    model = get_model("velocity")
    runs = _load_case(reference_runs, 10000.0)
    good = _lstsq(model, runs)
    names = list(model.param_names)
    theta = np.tile(good, (4, 1))
    theta[1, names.index("A23")] = -2e6      # negative spring: grows like exp(sqrt(2e6/m) t)
    theta[2, names.index("A22")] = 2.0 * 4404.0  # takes away more than the tractor's inertia
    theta[3, names.index("A21")] = -5e6      # negative damping
    res = simulate_loop(prepare_loop(runs, model), model, theta)
    assert res.stable[0].all()
    assert not res.stable[1].any() and {res.reason_text(1, i) for i in range(3)} == {"diverged"}
    assert {res.reason_text(2, i) for i in range(3)} == {"no mass"}
    assert not res.stable[3].any()
    assert np.isnan(res.unstable_at_s[0]).all() and np.isfinite(res.unstable_at_s[1:]).all()
    for arr in (res.speed_mps, res.displacement_m, res.accel_mps2, res.hitch_fx_N):
        assert np.all(np.isfinite(arr))
    assert REASONS[0] == ""


def test_bad_modes_and_runs_without_tyre_forces_are_refused(reference_runs):
    with pytest.raises(ValueError, match="mode"):
        prepare_loop(reference_runs[:1], get_model("velocity"), mode="tyre-pressure")
    bare = _arrays_run({})
    with pytest.raises(RunFormatError, match="tyre_fx"):
        prepare_loop([bare], get_model("velocity"))
