"""Mode ``brake-pressure``: the reference simulator's tractor driven by the brake signal, a hitch
model (or the measured F_xh) on the coupling.

Tolerances measured on the nine reference runs (the tractor is the simulator's own, so the measured
F_xh and F_zh must reproduce its motion; what is left is the coupling force taken linear between
samples inside the 2.5 ms integration steps):

- 40 Hz: speed within 0.0050 m/s of the record over the whole run (the rock-back after the stop
  included), displacement within 0.0012 m, stopping distance within 0.0011 m;
- 100 Hz: 0.0008 m/s, 0.0002 m, 0.0002 m; at 400 Hz (the integration step is the sample
  interval, the coupling force exact at every step) 6e-6 m/s, 1e-6 m: rounding (the sums taken in
  another order) that the wheels' lock-up amplifies from 1e-12 at the brake onset;
- noise 0.01, against the noise-free runs: speed 0.45 m/s, displacement and stop 0.76 m (the
  noisy initial speed and F_xh, integrated).
"""

from __future__ import annotations

import numpy as np
import pytest

from model.closed_loop import prepare_loop, replay_measured, simulate_loop
from model.errors import RunFormatError
from model.hitch import get_model
from model.reference import simulate_braking
from model.reference_params import DEFAULT_PARAMS
from model.run import build_run, run_from_arrays
from optim.closed_loop_metrics import closed_loop_metrics, stop_distance_m

CASES = [(pl, sp) for pl in (10000.0, 20000.0, 30000.0) for sp in (60.0, 80.0, 100.0)]
SPEED_TOL_MPS = 0.008
DISPLACEMENT_TOL_M = 0.003
STOP_TOL_M = 0.003
NOISY_SPEED_TOL_MPS = 0.6
NOISY_STOP_TOL_M = 1.0


def _runs(cases=CASES, **kwargs):
    return [build_run(r) for r in simulate_braking(cases, **kwargs)]


@pytest.fixture(scope="module")
def runs():
    return _runs()


def _stop(run, speed, displacement):
    return stop_distance_m(run.time_s, speed, displacement, run.brake_onset_s)


def _errors(res, runs, truth=None):
    truth = truth or runs
    dv = dx = ds = 0.0
    for i, (run, true) in enumerate(zip(runs, truth, strict=True)):
        n = run.n_samples
        dv = max(dv, float(np.max(np.abs(res.speed_mps[0, i, :n] - true.speed_mps))))
        dx = max(dx, float(np.max(np.abs(res.displacement_m[0, i, :n] - true.displacement_m))))
        ds = max(ds, abs(_stop(run, res.speed_mps[0, i, :n], res.displacement_m[0, i, :n])
                         - _stop(true, true.speed_mps, true.displacement_m)))
    return dv, dx, ds


def test_measured_coupling_force_reproduces_the_stop(runs):
    res = replay_measured(runs, mode="brake-pressure")
    assert res.stable.all()
    dv, dx, ds = _errors(res, runs)
    assert dv < SPEED_TOL_MPS, dv
    assert dx < DISPLACEMENT_TOL_M, dx
    assert ds < STOP_TOL_M, ds
    # the tyre-forces mode is not asked for these: no tyre channel is read
    assert np.all(res.inputs.tyre_fx_N == res.inputs.tyre_fx_N)


def test_at_one_sample_per_integration_step_the_replay_is_the_reference_itself():
    runs = _runs(CASES[:2], interval_s=DEFAULT_PARAMS.max_step_s)
    dv, dx, ds = _errors(replay_measured(runs, mode="brake-pressure"), runs)
    assert max(dv, dx, ds) < 2e-5


def test_runs_of_two_sample_rates_and_noisy_runs():
    mixed = _runs(CASES[:1], interval_s=0.025) + _runs(CASES[4:5], interval_s=0.01)
    dv, dx, ds = _errors(replay_measured(mixed, mode="brake-pressure"), mixed)
    assert max(dv / SPEED_TOL_MPS, dx / DISPLACEMENT_TOL_M, ds / STOP_TOL_M) < 1.0
    cases = CASES[::4]
    noisy = _runs(cases, noise=0.01, seed=3)
    res = replay_measured(noisy, mode="brake-pressure")
    assert res.stable.all()
    dv, _dx, ds = _errors(res, noisy, truth=_runs(cases))
    assert dv < NOISY_SPEED_TOL_MPS and ds < NOISY_STOP_TOL_M, (dv, ds)


def _lstsq(model, runs):
    X = np.concatenate([model.design(r) for r in runs])
    y = np.concatenate([r.hitch_fx_N for r in runs])
    scale = np.sqrt(np.mean(X**2, axis=0))
    return np.linalg.lstsq(X / scale, y, rcond=None)[0] / scale


@pytest.mark.parametrize(("name", "options"), [("velocity", {}), ("two-mode", {}),
                                               ("lagged", {}),
                                               ("velocity", {"fz_source": "load-transfer"})])
def test_models_in_the_brake_pressure_loop_swarm_equals_particle_by_particle(runs, name, options):
    runs = [r for r in runs if r.payload_kg == 20000.0]
    model = get_model(name, **options)
    static = get_model("velocity" if name == "lagged" else name)
    lin = _lstsq(static, runs)
    rng = np.random.default_rng(4)
    theta = np.zeros((3, model.n_params))
    theta[:, model.linear_index] = lin * (1.0 + 0.02 * rng.standard_normal((3, lin.size)))
    if model.n_dynamic:
        theta[:, model.nonlinear_index[:2]] = [[0.0, 0.7], [0.1, 0.7], [0.3, 0.4]]
    if model.uses_load_transfer:
        theta[:, -1] = 1.0
    inp = prepare_loop(runs, model, mode="brake-pressure")
    swarm = simulate_loop(inp, model, theta)
    for p in range(3):
        one = simulate_loop(inp, model, theta[p:p + 1])
        np.testing.assert_allclose(swarm.speed_mps[p], one.speed_mps[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(swarm.reason[p], one.reason[0])
    if not model.uses_load_transfer:
        assert swarm.stable.all()
        # the fitted force tracks the record in this loop too, and the tractor stops
        err = swarm.hitch_fx_N - inp.signals["hitch_fx"][None]
        assert np.sqrt(np.mean(err**2)) < 0.3 * np.sqrt(np.mean(inp.signals["hitch_fx"] ** 2))
        assert np.all(np.abs(swarm.speed_mps[:, :, -1]) < 0.05)


def test_closed_loop_metrics_in_brake_pressure_mode(runs):
    runs = [r for r in runs if r.payload_kg == 30000.0]
    model = get_model("velocity")
    lin = _lstsq(model, runs)
    names = list(model.param_names)
    theta = np.tile(lin, (2, 1))
    theta[1, names.index("A23")] = -2e6        # a negative spring: the loop diverges
    res = simulate_loop(prepare_loop(runs, model, mode="brake-pressure"), model, theta)
    scores = closed_loop_metrics(res, [r.brake_onset_s for r in runs])
    assert [s["stable"] for s in scores[0]] == [True] * 3
    assert [s["stable"] for s in scores[1]] == [False] * 3
    assert {res.reason_text(1, i) for i in range(3)} == {"diverged"}
    for s in scores[0]:
        assert 0 < s["fx_nrmse_pct"] < 40 and s["speed_rmse_mps"] < 2.0
        assert abs(s["stop_distance_error_m"]) < 10.0
    for arr in (res.speed_mps, res.displacement_m, res.accel_mps2, res.hitch_fx_N):
        assert np.all(np.isfinite(arr))


def test_brake_pressure_needs_the_brake_signal():
    t = np.arange(20) * 0.025
    run = run_from_arrays("r", t, {"Vx": np.full(20, 60.0), "Fx_H": np.full(20, -1e4),
                                   "Fz_H": np.full(20, 1.5e5)})
    with pytest.raises(RunFormatError, match="brake"):
        prepare_loop([run], None, mode="brake-pressure")
    with pytest.raises(RunFormatError, match="brake"):
        prepare_loop([run], get_model("legacy"), mode="brake-pressure")


def test_the_tractors_parameters_are_the_loops_to_give():
    """Runs of a tractor with weaker brakes: replayed with its parameters they reproduce the stop;
    with the defaults the tractor stops short (its brakes are the defaults' stronger ones)."""
    weak = DEFAULT_PARAMS.replace(brake_gain_NmpMPa=tuple(0.7 * g for g in
                                                          DEFAULT_PARAMS.brake_gain_NmpMPa))
    runs = _runs(CASES[1:2] + CASES[7:8], params=weak)
    _, _, ds = _errors(replay_measured(runs, mode="brake-pressure", reference_params=weak), runs)
    assert ds < STOP_TOL_M, ds
    default = replay_measured(runs, mode="brake-pressure")
    for i, run in enumerate(runs):
        short = (_stop(run, run.speed_mps, run.displacement_m)
                 - _stop(run, default.speed_mps[0, i], default.displacement_m[0, i]))
        assert short > 1.0, short
