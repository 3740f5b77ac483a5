"""The reference braking simulator: realism (each test a physical statement), calibration to the
thesis's Table 3, numerics (batch = single runs, step convergence, a clean stop) and determinism.

The nine runs are the session's ``reference_dir`` files (native CSV), read back through the
project's own reader, so every figure here is what a user of the files would measure.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.formats import expand_inputs, read_run
from model.reference import (
    CHANNELS,
    TABLE3_TRUCKSIM_RMS_N,
    generate_dataset,
    realism_figures,
    run_name,
    simulate_braking,
)
from model.reference_params import DEFAULT_PARAMS
from model.run import parse_thesis_name
from model.units import G0
from model.vehicle import DEFAULT_TRAILER_TARE_KG, TABLE1

NINE = [f"BR{p:02d}{s:03d}" for p in (10, 20, 30) for s in (60, 80, 100)]
LADEN = [n for n in NINE if not n.startswith("BR10")]
UNLADEN = [n for n in NINE if n.startswith("BR10")]
MPH60_KMH = 96.56064  # 60 mph


@pytest.fixture(scope="module")
def runs(reference_dir):
    out = {}
    for path, kwargs in expand_inputs([reference_dir]):
        run = read_run(path, **kwargs)
        out[run.name] = run
    return out


def _raw(run, channel):
    return run.raw_si(channel)[0]


def _stop_index(run):
    """First sample after the treadle moved at which the tractor's speed is zero or below."""
    t = run.time_s
    k = np.flatnonzero((t > DEFAULT_PARAMS.run_in_s) & (run.speed_mps <= 0.0))
    assert k.size, f"{run.name} never stops"
    return int(k[0])


def _m2(run):
    return DEFAULT_TRAILER_TARE_KG + run.payload_kg


# ----------------------------------------------------------------------------- the files


def test_nine_runs_are_named_after_the_thesis_and_recognised(runs):
    assert sorted(runs) == NINE
    for name, run in runs.items():
        payload, speed = parse_thesis_name(name)
        assert (run.payload_kg, run.speed_kmh) == (payload, speed)
        assert run.n_samples == 481 and run.dt_s == pytest.approx(0.025)
        assert run.time_s[-1] == pytest.approx(12.0)
        assert set(run.raw.names) == {c[0] for c in CHANNELS}
        # the speed channel at brake onset agrees with the name
        assert run.metadata["speed_kmh_from_channel"] == pytest.approx(speed, abs=0.1)
        assert run.metadata["warnings"] == []


def test_raw_runs_carry_trucksim_units_and_titles():
    raw = simulate_braking([(20000, 80)], params=DEFAULT_PARAMS.replace(duration_s=2.0))[0]
    units = dict(zip(raw.names, raw.units, strict=True))
    assert units["Vx"] == "km/h" and units["Ax"] == "g" and units["Fx_H"] == "N"
    assert units["Pbk_Con"] == "MPa" and units["Station"] == "m" and units["Pitch"] == "deg"
    assert raw.title.startswith("BR20080")
    assert parse_thesis_name(raw.title) == (20000.0, 80.0)
    assert raw.source == "BR20080.csv"


# ----------------------------------------------------------------------------- realism


@pytest.mark.parametrize("name", LADEN)
def test_laden_peak_deceleration_is_that_of_a_full_treadle_stop(runs, name):
    peak_g = -runs[name].accel_mps2.min() / G0
    assert 0.40 <= peak_g <= 0.65


@pytest.mark.parametrize("name", UNLADEN)
def test_unladen_deceleration_stays_within_the_tyre_limit(runs, name):
    run = runs[name]
    for accel in (run.accel_mps2, run.trailer_accel_mps2):
        assert -accel.min() / G0 <= DEFAULT_PARAMS.tyre_mu


@pytest.mark.parametrize("name", NINE)
def test_no_axle_transmits_more_than_friction_allows(runs, name):
    run = runs[name]
    for axle in (1, 2, 3):
        fx, fz = _raw(run, f"Fx_A{axle}"), _raw(run, f"Fz_A{axle}")
        assert np.all(np.abs(fx) <= DEFAULT_PARAMS.tyre_mu * fz + 1.0)


def test_fmvss121_loaded_combination_stops_from_60_mph_within_250_ft():
    # "Loaded": Table 1's semitrailer (m2 = 28 730 kg, 20 t of cargo on the 8 730 kg tare).
    payload = TABLE1.m2_kg - DEFAULT_TRAILER_TARE_KG
    raw = simulate_braking([(payload, MPH60_KMH)], params=DEFAULT_PARAMS.replace(duration_s=8.0))[0]
    t = raw.time_s
    vx = raw.data[:, raw.names.index("Vx")]
    station = raw.data[:, raw.names.index("Station")]
    t_apply = DEFAULT_PARAMS.run_in_s  # the treadle starts to move
    k = int(np.flatnonzero((t > t_apply) & (vx <= 0))[0])
    t_stop = t[k - 1] + vx[k - 1] / (vx[k - 1] - vx[k]) * (t[k] - t[k - 1])
    distance = np.interp(t_stop, t, station) - np.interp(t_apply, t, station)
    assert distance <= 76.2
    assert realism_figures(raw).stopping_distance_m == pytest.approx(distance, abs=1e-9)


@pytest.mark.parametrize("name", LADEN)
def test_laden_hitch_force_lies_between_minus_60_and_minus_150_kN(runs, name):
    fxh = runs[name].hitch_fx_N
    assert -150e3 <= fxh.min() <= -60e3


@pytest.mark.parametrize("name", NINE)
def test_static_vertical_hitch_force_is_the_load_transfer_value(runs, name):
    run = runs[name]
    m2 = _m2(run)
    expected = m2 * G0 * TABLE1.B2_m / (TABLE1.B2_m + TABLE1.C2_m)
    assert expected == pytest.approx(TABLE1.with_semitrailer_mass(m2).static_hitch_fz_N)
    steady = run.time_s < run.brake_onset_s
    assert np.all(np.abs(run.hitch_fz_N[steady] - expected) <= 0.01 * expected)


@pytest.mark.parametrize("name", NINE)
def test_at_rest_axle_loads_sum_to_the_combination_weight(runs, name):
    run = runs[name]
    weight = (TABLE1.m1_kg + _m2(run)) * G0
    total = sum(_raw(run, f"Fz_A{a}")[-1] for a in (1, 2, 3))
    assert total == pytest.approx(weight, rel=0.005)


@pytest.mark.parametrize("name", NINE)
def test_hitch_force_rms_matches_table3_trucksim_within_25_percent(runs, name):
    run = runs[name]
    window = run.window(0.0, 9.0)
    assert run.time_s[window][-1] - run.time_s[window][0] == pytest.approx(9.0)
    rms = float(np.sqrt(np.mean(run.hitch_fx_N[window] ** 2)))
    assert rms == pytest.approx(TABLE3_TRUCKSIM_RMS_N[name], rel=0.25)


@pytest.mark.parametrize("name", ["BR10060", "BR20080", "BR30100"])
def test_channels_obey_each_units_longitudinal_balance(runs, name):
    # Thesis Eq. 4 on level road, m2 a_x2 = F_x3 + F_xh - F_d2, and the tractor's counterpart.
    run = runs[name]
    rho_cd = 0.5 * DEFAULT_PARAMS.air_density_kgpm3 * TABLE1.Cd
    v1, v2 = run.speed_mps, run.trailer_speed_mps
    trailer = _raw(run, "Fx_A3") + run.hitch_fx_N - rho_cd * TABLE1.A2_m2 * v2 * np.abs(v2)
    tractor = (_raw(run, "Fx_A1") + _raw(run, "Fx_A2") - run.hitch_fx_N
               - rho_cd * TABLE1.A1_m2 * v1 * np.abs(v1))
    np.testing.assert_allclose(_m2(run) * run.trailer_accel_mps2, trailer, atol=1.0)
    np.testing.assert_allclose(TABLE1.m1_kg * run.accel_mps2, tractor, atol=1.0)


@pytest.mark.parametrize("name", NINE)
def test_signs_in_braking_follow_trucksim(runs, name):
    run = runs[name]
    onset, stop = run.brake_onset_s, run.time_s[_stop_index(run)]
    braking = (run.time_s > onset + 1.0) & (run.time_s < stop - 0.2)
    assert np.all(run.hitch_fx_N[braking] < 0)               # the semitrailer pushes
    assert np.all(run.hitch_fz_N[braking] > run.hitch_fz_N[0])  # load moves onto the hitch
    for axle in (1, 2, 3):
        assert np.all(_raw(run, f"Fx_A{axle}")[braking] < 0)
    assert np.all(_raw(run, "Pitch")[braking] > 0)           # nose down
    assert np.all(_raw(run, "Fz_A1")[braking] > _raw(run, "Fz_A1")[0])  # steer axle gains load
    assert run.brake_MPa.max() == pytest.approx(DEFAULT_PARAMS.brake_pressure_MPa)
    assert np.all(run.brake_MPa[run.time_s <= DEFAULT_PARAMS.run_in_s] == 0)


@pytest.mark.parametrize("name", NINE)
def test_run_in_is_steady(runs, name):
    run = runs[name]
    before = run.time_s <= DEFAULT_PARAMS.run_in_s
    assert np.all(np.abs(run.speed_mps[before] * 3.6 - run.speed_kmh) < 0.01)
    assert np.all(np.abs(run.accel_mps2[before]) < 1e-3 * G0)


@pytest.mark.parametrize("name", NINE)
def test_the_stop_is_clean_and_the_vehicle_stays_at_rest(runs, name):
    run = runs[name]
    k = _stop_index(run)
    t, station, ax = run.time_s, _raw(run, "Station"), run.accel_mps2
    peak_decel = -ax.min()
    after = t >= t[k]
    # the rock-back is the tyres' wind-up, a few centimetres, never a roll
    assert station[after].min() >= station[k] - 0.10
    # no acceleration spike: the forward rebound is a fraction of the braking deceleration
    assert ax[after].max() <= 0.3 * peak_decel
    settled = t >= t[k] + 1.5
    assert np.all(np.abs(run.speed_mps[settled]) < 0.01 / 3.6)
    assert np.all(np.abs(ax[settled]) < 1e-3 * G0)
    for wheel in ("L1", "R1", "L2", "R2", "L3", "R3"):
        assert np.all(_raw(run, f"AVy_{wheel}")[t >= t[k]] == 0)
    last2 = t >= t[-1] - 2.0
    assert np.ptp(station[last2]) < 1e-3


def test_vehicle_holds_on_a_downhill_grade_without_creeping():
    raw = simulate_braking([(20000, 60)], grade_deg=-5.0, params=DEFAULT_PARAMS.replace(duration_s=9.0))[0]
    col = {n: raw.data[:, j] for j, n in enumerate(raw.names)}
    t = raw.time_s
    stopped = np.flatnonzero((t > 1.0) & (col["Vx"] <= 0))[0]
    late = t >= t[stopped] + 2.0
    assert np.ptp(col["Station"][late]) < 1e-3
    assert np.all(np.abs(col["Vx"][late]) < 0.01)
    # on the slope the brakes carry the downhill pull: the tyres push back uphill (negative x)
    fx_total = col["Fx_A1"][-1] + col["Fx_A2"][-1] + col["Fx_A3"][-1]
    weight = (TABLE1.m1_kg + DEFAULT_TRAILER_TARE_KG + 20000) * G0
    assert fx_total == pytest.approx(weight * math.sin(math.radians(-5.0)), rel=0.01)


# ----------------------------------------------------------------------------- numerics


def test_batch_gives_the_same_runs_as_single_integrations():
    cases = [(10000, 60), (20000, 100), (30000, 80)]
    short = DEFAULT_PARAMS.replace(duration_s=3.0)
    batch = simulate_braking(cases, params=short)
    for case, raw in zip(cases, batch, strict=True):
        single = simulate_braking([case], params=short)[0]
        assert np.array_equal(single.data, raw.data)


def test_halving_the_step_changes_no_figure_noticeably():
    cases = [(10000, 100), (30000, 60)]
    short = DEFAULT_PARAMS.replace(duration_s=7.0)
    coarse = simulate_braking(cases, params=short)
    fine = simulate_braking(cases, params=short.replace(max_step_s=short.max_step_s / 2))
    for a, b in zip(coarse, fine, strict=True):
        fa, fb = realism_figures(a), realism_figures(b)
        assert fa.rms_fx_h_N == pytest.approx(fb.rms_fx_h_N, rel=0.01)
        assert fa.stopping_distance_m == pytest.approx(fb.stopping_distance_m, rel=0.005)
        assert fa.peak_decel_g == pytest.approx(fb.peak_decel_g, rel=0.01)


def test_output_interval_is_selectable():
    raw = simulate_braking([(20000, 60)], interval_s=0.01, params=DEFAULT_PARAMS.replace(duration_s=2.0))[0]
    assert raw.time_s.shape == (201,)
    np.testing.assert_allclose(np.diff(raw.time_s), 0.01)


# ----------------------------------------------------------------------------- determinism, noise


def test_same_arguments_give_bit_identical_files(reference_dir, tmp_path):
    generate_dataset(tmp_path, fmt="csv-native", interval_s=0.025)
    names = sorted(p.name for p in reference_dir.iterdir())
    assert names == sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 10
    for name in names:
        assert (tmp_path / name).read_bytes() == (reference_dir / name).read_bytes(), name


def test_sensor_noise_is_seeded_and_scaled():
    short = DEFAULT_PARAMS.replace(duration_s=4.0)
    cases = [(10000, 60), (30000, 100)]
    clean = simulate_braking(cases, params=short)
    noisy = simulate_braking(cases, params=short, noise=0.02, seed=7)
    again = simulate_braking(cases[1:], params=short, noise=0.02, seed=7)
    other = simulate_braking(cases, params=short, noise=0.02, seed=8)
    assert np.array_equal(noisy[1].data, again[0].data)  # independent of the batch it is in
    assert not np.array_equal(noisy[1].data, other[1].data)
    for c, n in zip(clean, noisy, strict=True):
        j = c.names.index("Fx_H")
        ratio = np.std(n.data[:, j] - c.data[:, j]) / np.std(c.data[:, j])
        assert ratio == pytest.approx(0.02, rel=0.2)
        for quiet in ("Station", "Xo", "Xo_2", "Pbk_Con"):
            q = c.names.index(quiet)
            assert np.array_equal(n.data[:, q], c.data[:, q])
        np.testing.assert_array_equal(n.time_s, c.time_s)


# ----------------------------------------------------------------------------- names and errors


def test_run_names_follow_the_thesis_scheme():
    assert run_name(10000, 60) == "BR10060"
    assert run_name(30000, 100) == "BR30100"
    assert run_name(0, 5) == "BR00005"
    for payload, speed in ((15500, 80), (20000, 80.5), (120000, 80), (20000, 1000)):
        with pytest.raises(ValueError, match="BRmmsss"):
            run_name(payload, speed)


def test_bad_arguments_raise_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="no configurations"):
        simulate_braking([])
    with pytest.raises(ValueError, match="payload"):
        simulate_braking([(-1.0, 60)])
    with pytest.raises(ValueError, match="speed"):
        simulate_braking([(10000, 0)])
    with pytest.raises(ValueError, match="interval"):
        simulate_braking([(10000, 60)], interval_s=0)
    with pytest.raises(ValueError, match="noise"):
        simulate_braking([(10000, 60)], noise=-1)
    with pytest.raises(ValueError, match="unknown format"):
        generate_dataset(tmp_path, fmt="xls")
    with pytest.raises(ValueError, match="BRmmsss"):
        generate_dataset(tmp_path, payloads_kg=[12345])
    with pytest.raises(ValueError, match="duplicate"):
        generate_dataset(tmp_path, payloads_kg=[10000, 10000])
    assert list(tmp_path.iterdir()) == []
