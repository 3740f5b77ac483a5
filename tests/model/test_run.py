"""From a file to a Run: channel roles, units, load case from names, derived channels, validation.

Every case goes through a real file written in a real format, then ``read_run``/``read_run_files``.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from model.errors import RunFormatError
from model.formats import (
    expand_inputs,
    read_raw,
    read_raw_files,
    read_run,
    read_run_files,
    write_run,
)
from model.formats.csv import format_csv
from model.run import G0, RawRun

DT = 0.025


def braking(n: int = 400, v0_kmh: float = 80.0, onset_s: float = 1.0, names=None, units=None,
            title: str = "", t0: float = 0.0) -> RawRun:
    """A plausible braking run in VehicleSim units: speed falls at 0.5 g after ``onset_s``."""
    t = t0 + np.arange(n) * DT
    braking_ = t >= t0 + onset_s
    ax_g = np.where(braking_, -0.5, 0.0)
    v = np.maximum(v0_kmh + (np.cumsum(ax_g) - ax_g) * DT * G0 * 3.6, 0.0)  # v0 at onset
    channels = {
        "Vx": v,
        "Ax": ax_g,
        "Station": 1000.0 + np.cumsum(v / 3.6) * DT,
        "Fx_H": np.where(braking_, -80e3, 1e3),
        "Fz_H": np.where(braking_, 160e3, 147e3),
        "Pbk_Con": np.where(braking_, 0.8, 0.0),
        "PbkCh_L1": np.where(braking_, 0.7, 0.0),
        "Fx_H2": np.where(braking_, -40e3, 0.0),
    }
    names = tuple(names or channels)
    data = np.column_stack([channels[k] for k in names])
    units = tuple(units) if units else (None,) * len(names)
    return RawRun("mem", "memory", names, units, data, t, title=title)


def test_roles_and_si_units_from_a_native_csv(tmp_path):
    path = write_run(braking(), tmp_path / "BR20080.csv", "csv-native")[0]
    run = read_run(path)
    assert run.name == "BR20080"
    assert run.payload_kg == 20000.0 and run.speed_kmh == 80.0
    assert run.metadata["payload_source"] == "name" and run.metadata["speed_source"] == "name"
    assert run.speed_mps[0] == pytest.approx(80.0 / 3.6)
    assert run.accel_mps2[-1] == pytest.approx(-0.5 * G0)  # Ax in g by VehicleSim default
    assert run.metadata["accel_source"] == "channel"
    assert run.brake_onset_s == pytest.approx(1.0)
    assert run.hitch_fx_N.min() == -80e3 and run.brake_MPa.max() == 0.8
    assert run.channels["brake"] == "Pbk_Con"


def test_payload_and_speed_from_the_title(tmp_path):
    path = write_run(braking(v0_kmh=100.0, title="BR30100 laden stop"), tmp_path / "LastRun.erd", "erd")[0]
    run = read_run(path)
    assert (run.payload_kg, run.speed_kmh) == (30000.0, 100.0)
    assert run.metadata["warnings"] == []


def test_arguments_override_the_name(tmp_path):
    path = write_run(braking(), tmp_path / "BR20080.csv", "csv-native")[0]
    run = read_run(path, payload_kg=12345, speed_kmh=79.0, name="mine")
    assert (run.name, run.payload_kg, run.speed_kmh) == ("mine", 12345.0, 79.0)
    assert run.metadata["payload_source"] == "argument"


def test_speed_from_the_channel_at_brake_onset(tmp_path):
    path = write_run(braking(v0_kmh=72.0, onset_s=2.0), tmp_path / "plain.csv", "csv-native")[0]
    run = read_run(path)
    assert run.payload_kg is None
    assert run.metadata["speed_source"] == "channel"
    assert run.speed_kmh == pytest.approx(72.0, abs=1e-6)


def test_name_and_speed_channel_disagreeing_by_more_than_2_kmh_warns(tmp_path):
    path = write_run(braking(v0_kmh=85.0), tmp_path / "BR10080.csv", "csv-native")[0]
    run = read_run(path)
    assert run.speed_kmh == 80.0
    assert run.metadata["speed_kmh_from_channel"] == pytest.approx(85.0)
    (warning,) = run.metadata["warnings"]
    assert "80 km/h" in warning and "85.00 km/h" in warning and "'Vx'" in warning
    close = write_run(braking(v0_kmh=81.5), tmp_path / "BR10080b.csv", "csv-native")[0]
    assert read_run(close).metadata["warnings"] == []


def test_accel_from_differentiated_speed_when_ax_is_absent(tmp_path):
    raw = braking(names=["Vx", "Fx_H", "Fz_H", "Pbk_Con"])
    run = read_run(write_run(raw, tmp_path / "noax.csv", "csv-native")[0])
    assert run.metadata["accel_source"] == "differentiated speed"
    np.testing.assert_allclose(run.accel_mps2, np.gradient(run.speed_mps, run.time_s))
    assert run.accel_mps2[200] == pytest.approx(-0.5 * G0, rel=1e-9)


def test_displacement_is_the_trapezoid_integral_from_the_first_sample(tmp_path):
    raw = braking(t0=3.0)  # Station starts at 1000 m and time at 3 s: neither matters
    run = read_run(write_run(raw, tmp_path / "x.vs", "vs64")[0])
    v = run.speed_mps
    expected = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * DT)])
    np.testing.assert_allclose(run.displacement_m, expected, rtol=1e-12, atol=1e-12)
    assert run.displacement_m[0] == 0.0


def test_channel_map_names_other_channels(tmp_path):
    path = write_run(braking(), tmp_path / "r.csv", "csv-native")[0]
    run = read_run(path, channel_map={"brake": "PbkCh_L1", "hitch_fx": "Fx_H2"})
    assert run.channels["brake"] == "PbkCh_L1" and run.channels["hitch_fx"] == "Fx_H2"
    assert run.brake_MPa.max() == 0.7 and run.hitch_fx_N.min() == -40e3


def test_channel_map_naming_an_absent_channel(tmp_path):
    path = write_run(braking(), tmp_path / "r.csv", "csv-native")[0]
    with pytest.raises(RunFormatError) as info:
        read_run(path, channel_map={"brake": "PbkCh_L9"})
    assert info.value.source == "r.csv" and info.value.location == "channel 'PbkCh_L9'"
    assert "PbkCh_L1" in str(info.value)


def test_unknown_channel_map_role(tmp_path):
    path = write_run(braking(), tmp_path / "r.csv", "csv-native")[0]
    with pytest.raises(RunFormatError, match=r"r\.csv: unknown channel role\(s\) 'brakes'; expected"):
        read_run(path, channel_map={"brakes": "Pbk_Con"})


def test_missing_required_channel_is_named_with_the_closest_names(tmp_path):
    raw = braking(names=["Vx", "Ax", "Fz_H", "Pbk_Con", "Fx_H2"])
    run = read_run(write_run(raw, tmp_path / "nofx.csv", "csv-native")[0])
    assert run.hitch_fx_N is None
    with pytest.raises(RunFormatError) as info:
        run.require("hitch_fx")
    msg = str(info.value)
    assert info.value.source == "nofx.csv" and info.value.location == "channel 'Fx_H'"
    assert "missing required channel 'Fx_H'" in msg and "Fx_H2" in msg


def test_unknown_unit_on_a_used_channel_is_an_error(tmp_path):
    units = ["leagues", "g", "m", "N", "N", "MPa", "MPa", "N"]
    path = write_run(braking(units=units), tmp_path / "u.erd", "erd")[0]
    with pytest.raises(RunFormatError) as info:
        read_run(path)
    assert info.value.source == "u.erd" and info.value.location == "channel 'Vx'"
    assert "unknown speed unit 'leagues'" in str(info.value) and "km/h" in str(info.value)


def test_unknown_unit_on_an_unused_channel_is_fine(tmp_path):
    raw = braking()
    raw = RawRun(raw.source, raw.format, (*raw.names, "Odd"), (*raw.units, "furlong"),
                 np.column_stack([raw.data, np.zeros(raw.data.shape[0])]), raw.time_s)
    assert read_run(write_run(raw, tmp_path / "ok.erd", "erd")[0]).raw.units[-1] == "furlong"


def _csv_with(tmp_path, edit) -> str:
    text = format_csv(braking(n=40), "csv-native").decode().splitlines()
    edit(text)
    path = tmp_path / "edited.csv"
    path.write_text("\n".join(text) + "\n")
    return path


def test_nan_in_a_used_channel(tmp_path):
    def edit(lines):
        cells = lines[12].split(", ")
        cells[1] = "nan"  # Vx at sample 11 (line 13 of the file)
        lines[12] = ", ".join(cells)
    with pytest.raises(RunFormatError) as info:
        read_run(_csv_with(tmp_path, edit))
    assert info.value.location == "channel 'Vx', sample 11" and "NaN or inf" in str(info.value)


def test_inf_in_a_used_channel(tmp_path):
    def edit(lines):
        cells = lines[5].split(", ")
        cells[4] = "inf"  # Fx_H at sample 4
        lines[5] = ", ".join(cells)
    with pytest.raises(RunFormatError, match=r"edited\.csv: channel 'Fx_H', sample 4: NaN or inf"):
        read_run(_csv_with(tmp_path, edit))


def test_nan_in_an_unused_channel_is_fine(tmp_path):
    raw = braking(n=40)
    raw = RawRun(raw.source, raw.format, (*raw.names, "Spare"), (*raw.units, None),
                 np.column_stack([raw.data, np.full(40, np.nan)]), raw.time_s)
    assert read_run(write_run(raw, tmp_path / "spare.csv", "csv-native")[0]).n_samples == 40


def test_time_not_strictly_increasing(tmp_path):
    def edit(lines):
        lines[8], lines[9] = lines[9], lines[8]
    with pytest.raises(RunFormatError, match=r"edited\.csv: sample 8: time not strictly increasing \(0\.2 then 0\.175 s\)"):
        read_run(_csv_with(tmp_path, edit))


def test_time_not_uniformly_sampled(tmp_path):
    def edit(lines):
        del lines[20]
    with pytest.raises(RunFormatError, match=r"edited\.csv: sample 19: time not uniformly sampled"):
        read_run(_csv_with(tmp_path, edit))


def test_too_few_samples(tmp_path):
    path = write_run(braking(n=5), tmp_path / "short.csv", "csv-native")[0]
    with pytest.raises(RunFormatError, match=r"short\.csv: only 5 samples; a fit needs at least"):
        read_run(path)


def test_empty_file_on_disk(tmp_path):
    (tmp_path / "empty.erd").write_bytes(b"")
    with pytest.raises(RunFormatError, match=r"empty\.erd: empty file"):
        read_run(tmp_path / "empty.erd")


def test_file_of_blanks_only():
    with pytest.raises(RunFormatError, match=r"blank\.csv: empty file \(5 bytes of blanks only\)"):
        read_raw_files({"blank.csv": b"  \r\n\t"})


def test_unknown_format(tmp_path):
    (tmp_path / "noise.csv").write_bytes(np.random.default_rng(0).integers(0, 256, 500, dtype=np.uint8).tobytes())
    with pytest.raises(RunFormatError, match=r"noise\.csv: unknown format: binary data"):
        read_run(tmp_path / "noise.csv")
    (tmp_path / "notes.csv").write_text("hello world\nsecond line\n")
    with pytest.raises(RunFormatError, match=r"notes\.csv: unknown format: text whose first line is 'hello world'"):
        read_run(tmp_path / "notes.csv")


def test_no_such_file(tmp_path):
    with pytest.raises(RunFormatError, match="no such file"):
        read_run(tmp_path / "nope.csv")


def test_upload_of_two_csvs_is_a_mismatch():
    data = format_csv(braking(n=20), "csv-native")
    with pytest.raises(RunFormatError, match=r"mismatched files: a\.csv, b\.csv are each a run"):
        read_raw_files({"a.csv": data, "b.csv": data})


def test_upload_of_a_csv_with_a_stray_bin():
    with pytest.raises(RunFormatError, match=r"a\.csv: mismatched files: .* but x\.bin came with it"):
        read_raw_files({"a.csv": format_csv(braking(n=20), "csv-native"), "x.bin": b"\x00" * 16})


def test_upload_and_file_give_the_same_run_and_digest(tmp_path):
    files = write_run(braking(), tmp_path / "BR20060.erd", "erd")
    primary, sibling = (f.read_bytes() for f in files)
    from_disk = read_run(files[0])
    uploaded = read_run_files({"BR20060.erd": primary, "BR20060.bin": sibling})
    assert uploaded.sha256 == from_disk.sha256 == hashlib.sha256(primary + sibling).hexdigest()
    assert (uploaded.payload_kg, uploaded.speed_kmh) == (20000.0, 60.0)
    np.testing.assert_array_equal(uploaded.hitch_fx_N, from_disk.hitch_fx_N)


def test_same_run_in_every_format_gives_the_same_si_signals(tmp_path):
    raw = braking(units=["km/h", "g", "m", "N", "N", "MPa", "MPa", "N"])
    ref = None
    for fmt, suffix in [("csv-native", ".csv"), ("csv-converted", ".csv"), ("erd", ".erd"),
                        ("vs32", ".vs"), ("vs64", ".vs"), ("mat", ".mat")]:
        run = read_run(write_run(raw, tmp_path / f"BR20080_{fmt}{suffix}", fmt)[0])
        assert run.format == fmt and (run.payload_kg, run.speed_kmh) == (20000.0, 80.0)
        if ref is None:
            ref = run
            continue
        for attr in ("speed_mps", "accel_mps2", "hitch_fx_N", "hitch_fz_N", "brake_MPa", "displacement_m"):
            np.testing.assert_allclose(getattr(run, attr), getattr(ref, attr), rtol=1e-6, atol=1e-6,
                                       err_msg=f"{fmt} {attr}")


@pytest.mark.parametrize(("fmt", "suffix"), [("csv-native", ".csv"), ("mat", ".mat")])
def test_unitless_formats_are_written_in_vehiclesim_units(tmp_path, fmt, suffix):
    raw = braking(n=40)
    si = RawRun(raw.source, raw.format, raw.names[:4], ("m/s", "m/s2", "km", "kN"),
                np.column_stack([raw.data[:, 0] / 3.6, raw.data[:, 1] * G0, raw.data[:, 2] / 1e3,
                                 raw.data[:, 3] / 1e3]), raw.time_s)
    run = read_run(write_run(si, tmp_path / f"si{suffix}", fmt)[0])
    ref = read_run(write_run(raw, tmp_path / f"ref{suffix}", fmt)[0])
    np.testing.assert_allclose(run.speed_mps, ref.speed_mps, rtol=1e-12)
    np.testing.assert_allclose(run.accel_mps2, ref.accel_mps2, rtol=1e-12)
    np.testing.assert_allclose(run.hitch_fx_N, ref.hitch_fx_N, rtol=1e-12)
    assert read_raw(tmp_path / f"si{suffix}").data[0, 2] == pytest.approx(1000.0 + 80 / 3.6 * DT)


def test_expand_inputs_reads_the_manifest_and_skips_siblings(tmp_path):
    raw = braking(n=40)
    write_run(raw, tmp_path / "BR10060.csv", "csv-native")
    write_run(raw, tmp_path / "a.erd", "erd")
    write_run(raw, tmp_path / "b.vs", "vs32")
    manifest = {"generator": {}, "runs": [
        {"name": "BR10060", "file": "BR10060.csv", "files": ["BR10060.csv"], "format": "csv-native",
         "payload_kg": 10000, "speed_kmh": 60},
        {"name": "a", "file": "a.erd", "files": ["a.erd", "a.bin"], "format": "erd",
         "payload_kg": 25000, "speed_kmh": 70},
    ]}
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    found = expand_inputs([tmp_path])
    assert [p.name for p, _ in found] == ["BR10060.csv", "a.erd", "b.vs"]
    assert found[0][1] == {"payload_kg": 10000.0, "speed_kmh": 60.0}
    assert found[1][1] == {"payload_kg": 25000.0, "speed_kmh": 70.0}
    assert found[2][1] == {}
    again = expand_inputs([tmp_path / "a.bin", tmp_path / "a.erd"])  # a sibling stands for its header
    assert [p.name for p, _ in again] == ["a.erd"]
    run = read_run(found[1][0], **found[1][1])
    assert run.payload_kg == 25000.0


def test_expand_inputs_errors(tmp_path):
    with pytest.raises(RunFormatError, match="no such file or directory"):
        expand_inputs([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(RunFormatError, match="no run files"):
        expand_inputs([tmp_path / "empty"])
    write_run(braking(n=20), tmp_path / "r.csv", "csv-native")
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(RunFormatError, match=r"manifest\.json: line 1: manifest is not valid JSON"):
        expand_inputs([tmp_path / "r.csv"])


@pytest.mark.parametrize("value", ["ten", [1], True, "NaN", None])
def test_manifest_number_that_is_not_one_names_the_entry(tmp_path, value):
    write_run(braking(n=20), tmp_path / "BR10060.csv", "csv-native")
    entries = [{"file": "other.csv", "payload_kg": 1000},
               {"file": "BR10060.csv", "payload_kg": 10000, "speed_kmh": value}]
    (tmp_path / "manifest.json").write_text(json.dumps({"runs": entries}))
    if value is None:  # absent: the run's name gives the speed
        assert expand_inputs([tmp_path])[0][1] == {"payload_kg": 10000.0}
        return
    with pytest.raises(RunFormatError) as info:
        expand_inputs([tmp_path])
    assert info.value.source.endswith("manifest.json") and info.value.location == "runs[1]"
    assert f"speed_kmh of 'BR10060.csv' is {value!r}; expected a finite number" in str(info.value)


def test_read_raw_keeps_aliases_for_lookup(tmp_path):
    raw = braking(names=["Vx", "Ax", "Fx_H", "Pbk_Con"])
    raw = RawRun(raw.source, raw.format, raw.names, raw.units, raw.data, raw.time_s,
                 aliases=(("Speed",), (), (), ()))
    back = read_raw(write_run(raw, tmp_path / "al.vs", "vs32")[0])
    assert back.column("Speed") == 0


def test_speed_that_disagrees_with_station_warns(tmp_path):
    raw = braking()
    col = raw.names.index("Vx")
    raw.data[:, col] /= 3.6  # m/s values in a file that says km/h (the CSV default)
    run = read_run(write_run(raw, tmp_path / "BR20080.csv", "csv-native")[0])
    (warning,) = [w for w in run.metadata["warnings"] if "Station" in w]
    assert "'Vx' integrates to" in warning and "check the speed channel's units" in warning


def test_speed_and_station_agreeing_do_not_warn(tmp_path):
    run = read_run(write_run(braking(), tmp_path / "BR20080.csv", "csv-native")[0])
    assert not [w for w in run.metadata["warnings"] if "Station" in w]


def test_nan_in_station_costs_only_the_cross_check(tmp_path):
    raw = braking()
    raw.data[5, raw.names.index("Station")] = np.nan
    run = read_run(write_run(raw, tmp_path / "BR20080.csv", "csv-native")[0])
    assert run.n_samples == raw.data.shape[0]
    assert any("'Station' has NaN or inf" in w for w in run.metadata["warnings"])


@pytest.mark.parametrize("fmt,data_suffix", [("erd", ".bin"), ("vs64", ".vsb")])
def test_upload_pair_under_two_names_is_a_mismatch(tmp_path, fmt, data_suffix):
    header, data = write_run(braking(), tmp_path / f"BR10060{'.erd' if fmt == 'erd' else '.vs'}", fmt)
    files = {header.name: header.read_bytes(), f"BR10080{data_suffix}": data.read_bytes()}
    with pytest.raises(RunFormatError, match=rf"BR10060\.\w+: mismatched pair: BR10080\{data_suffix} "
                                             rf"is not BR10060\{data_suffix}"):
        read_raw_files(files)
    # the same bytes under the solver's names are one run, whatever the case of the names
    files = {header.name: header.read_bytes(), f"br10060{data_suffix.upper()}": data.read_bytes()}
    assert read_raw_files(files).names == braking().names
