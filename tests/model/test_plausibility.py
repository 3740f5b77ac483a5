"""Values beyond any vehicle are refused when a run is built (docs/limits.md), real ones pass."""

from __future__ import annotations

import numpy as np
import pytest

from model.errors import RunFormatError
from model.formats import expand_inputs, read_run, read_run_files, write_run
from model.plausibility import LIMITS, TIME_LIMIT_S
from model.run import DEFAULT_CHANNELS, RawRun, build_run

N = 40
T = np.arange(N) * 0.025


def _csv(fx_h: list[str]) -> bytes:
    """A native CSV braking run (units as TruckSim writes them: km/h, g, N, MPa)."""
    rows = ["Time,Vx,Ax,Fx_H,Pbk_Con"]
    for i, t in enumerate(T):
        rows.append(f"{t:.3f}, {80 - i * 0.5:.3f}, -0.3, {fx_h[i]}, 0.6")
    return ("\n".join(rows) + "\n").encode()


def test_one_hitch_force_sample_of_1e308_is_refused_at_read():
    cells = ["-21000.5"] * N
    cells[17] = "1e308"
    with pytest.raises(RunFormatError) as info:
        read_run_files({"huge.csv": _csv(cells)})
    err = info.value
    assert err.source == "huge.csv"
    assert err.location == "channel 'Fx_H', sample 17"
    assert "1e+308 N" in err.message and "t = 0.425 s" in err.message
    assert "|hitch_fx| <= 1e+08 N" in err.message and "docs/limits.md" in err.message


def test_a_realistic_run_passes():
    run = read_run_files({"fine.csv": _csv(["-21000.5"] * N)})
    assert run.hitch_fx_N is not None and run.hitch_fx_N[0] == -21000.5
    assert run.speed_mps[0] == pytest.approx(80 / 3.6)


def _raw(channels: dict[str, np.ndarray], units: dict[str, str] | None = None,
         time_s: np.ndarray = T) -> RawRun:
    units = units or {}
    names = tuple(channels)
    return RawRun("r.erd", "erd", names, tuple(units.get(n) for n in names),
                  np.column_stack([channels[n] for n in names]), time_s)


@pytest.mark.parametrize("role", sorted(LIMITS))
def test_each_role_refused_just_above_its_limit_and_passes_at_it(role):
    channel = DEFAULT_CHANNELS[role]
    si_unit = {"speed": "m/s", "trailer_speed": "m/s", "accel": "m/s2", "trailer_accel": "m/s2",
               "hitch_fx": "N", "hitch_fz": "N", "brake": "MPa", "station": "m"}[role]
    at = np.full(N, LIMITS[role])
    if role == "station":
        at = np.linspace(0, LIMITS[role], N)  # a station advances
    build_run(_raw({channel: -at}, {channel: si_unit}))
    above = at.copy()
    above[-1] = np.nextafter(LIMITS[role], np.inf)
    with pytest.raises(RunFormatError) as info:
        build_run(_raw({channel: above}, {channel: si_unit}))
    assert info.value.location == f"channel {channel!r}, sample {N - 1}"
    assert f"<= {LIMITS[role]:g} {si_unit}" in info.value.message


def test_a_value_that_overflows_in_the_unit_conversion_is_implausible_not_nan():
    fx = np.full(N, 2.0)
    fx[3] = 1e308  # kN: 1e311 N is inf
    with pytest.raises(RunFormatError) as info:
        build_run(_raw({"Fx_H": fx}, {"Fx_H": "kN"}))
    assert info.value.location == "channel 'Fx_H', sample 3"
    assert "(1e+308 kN in the file)" in info.value.message


def test_the_file_value_and_unit_are_quoted_beside_the_si_value():
    vx = np.full(N, 80.0)
    vx[5] = 900.0  # km/h: 250 m/s
    with pytest.raises(RunFormatError, match=r"speed of 250 m/s \(900 km/h in the file\) at "
                                             r"t = 0\.125 s is beyond any vehicle"):
        build_run(_raw({"Vx": vx}, {"Vx": "km/h"}))


def test_acceleration_differentiated_from_a_jumping_speed_is_refused():
    vx = np.full(N, 20.0)
    vx[20:] = 40.0  # m/s: a 20 m/s jump in one 25 ms step, 400 m/s^2
    with pytest.raises(RunFormatError) as info:
        build_run(_raw({"Vx": vx}, {"Vx": "m/s"}))
    assert info.value.location == "channel 'Vx', sample 19"
    assert "acceleration differentiated from the speed" in info.value.message


def test_nan_in_the_file_is_still_the_finite_value_checks_message():
    fx = np.full(N, 1.0)
    fx[2] = np.inf
    with pytest.raises(RunFormatError, match="NaN or inf at t = 0.05 s"):
        build_run(_raw({"Fx_H": fx}))


def test_a_huge_sample_time_is_refused_before_the_step_checks():
    t = np.arange(N) * 1e306
    with pytest.raises(RunFormatError) as info:
        build_run(_raw({"Fx_H": np.ones(N)}, time_s=t))
    assert info.value.location == "sample 1" and f"|t| <= {TIME_LIMIT_S:g} s" in info.value.message


def test_a_channel_of_no_role_is_not_checked():
    build_run(_raw({"Fx_H": np.ones(N), "Xo": np.full(N, 1e300)}))


def test_the_reference_runs_pass(reference_dir):
    inputs = expand_inputs([reference_dir])
    assert len(inputs) == 9
    for path, kwargs in inputs:
        run = read_run(path, **kwargs)
        assert run.hitch_fx_N is not None and np.all(np.abs(run.hitch_fx_N) < LIMITS["hitch_fx"])


@pytest.mark.parametrize("fmt", ["erd", "vs32", "csv-native", "mat"])
def test_refused_in_every_format(tmp_path, fmt):
    fz = np.full(N, 1e5)
    fz[9] = -3e8
    raw = _raw({"Vx": np.full(N, 60.0), "Fz_H": fz}, {"Vx": "km/h", "Fz_H": "N"})
    path = write_run(raw, tmp_path / f"r{ {'vs32': '.vs', 'csv-native': '.csv'}.get(fmt, '.' + fmt)}",
                     fmt)[0]
    with pytest.raises(RunFormatError) as info:
        read_run(path)
    assert info.value.location == "channel 'Fz_H', sample 9"
