"""VS: JSON header + .vsb (six int32 then float32 or float64 records), and a header that disagrees."""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.errors import RunFormatError
from model.formats import detect_format, read_raw, read_raw_files, read_run, write_run
from model.run import RawRun


def _raw(n: int = 25, t0: float = 1.0) -> RawRun:
    rng = np.random.default_rng(11)
    return RawRun(source="mem", format="memory", names=("Vx", "Ax", "Fx_H"), units=("km/h", "g", "kN"),
                  data=rng.normal(size=(n, 3)) * [80.0, 0.4, 60.0], time_s=t0 + np.arange(n) * 0.025,
                  title="VS test", long_names=("Speed", "Accel", "Hitch force"))


@pytest.mark.parametrize(("fmt", "bpv"), [("vs32", 4), ("vs64", 8)])
def test_round_trip(tmp_path, fmt, bpv):
    raw = _raw()
    files = write_run(raw, tmp_path / "r.vs", fmt)
    assert files == [tmp_path / "r.vs", tmp_path / "r.vsb"]
    head = np.frombuffer(files[1].read_bytes()[:24], "<i4")
    assert head.tolist() == [1, 0, 0, 0, bpv, 3]
    assert files[1].stat().st_size == 24 + 25 * 3 * bpv
    doc = json.loads(files[0].read_text())["VsChannelGroup"]
    assert doc["Channels"][2]["Name Aliases"] == ["Fx_H"] and doc["Channels"][2]["Units"] == "kN"
    back = read_raw(files[0])
    assert back.format == fmt
    assert back.names == raw.names and back.units == raw.units and back.title == "VS test"
    assert back.long_names == raw.long_names
    expected = raw.data.astype(np.float32) if bpv == 4 else raw.data
    np.testing.assert_array_equal(back.data, expected)
    np.testing.assert_allclose(back.time_s, raw.time_s, rtol=0, atol=1e-12)
    assert detect_format({f.name: f.read_bytes() for f in files}) == fmt


def test_units_from_the_vs_header_are_converted(tmp_path):
    run = read_run(write_run(_raw(), tmp_path / "r.vs", "vs64")[0])
    np.testing.assert_allclose(run.hitch_fx_N, _raw().data[:, 2] * 1e3)


def _pair(tmp_path, fmt="vs32"):
    files = write_run(_raw(), tmp_path / "r.vs", fmt)
    return {"r.vs": files[0].read_bytes(), "r.vsb": files[1].read_bytes()}


def test_vsb_channel_count_disagreeing_with_vs(tmp_path):
    files = _pair(tmp_path)
    vsb = bytearray(files["r.vsb"])
    vsb[20:24] = np.array([4], "<i4").tobytes()
    with pytest.raises(RunFormatError) as info:
        read_raw_files({"r.vs": files["r.vs"], "r.vsb": bytes(vsb)})
    assert info.value.source == "r.vsb" and info.value.location == "header"
    assert "4 channels" in str(info.value) and "lists 3" in str(info.value)


def test_vsb_bytes_per_value_neither_4_nor_8(tmp_path):
    files = _pair(tmp_path)
    vsb = bytearray(files["r.vsb"])
    vsb[16:20] = np.array([6], "<i4").tobytes()
    with pytest.raises(RunFormatError, match=r"r\.vs: mismatched pair: r\.vsb does not start with a \.vsb header"):
        read_raw_files({"r.vs": files["r.vs"], "r.vsb": bytes(vsb)})


def test_vsb_bytes_per_value_disagreeing_with_its_size(tmp_path):
    files = _pair(tmp_path, "vs32")
    vsb = bytearray(files["r.vsb"])
    vsb[16:20] = np.array([8], "<i4").tobytes()  # says float64, holds 25 float32 records
    with pytest.raises(RunFormatError) as info:
        read_raw_files({"r.vs": files["r.vs"], "r.vsb": bytes(vsb)})
    assert info.value.source == "r.vsb" and "24-byte records" in str(info.value)
    assert info.value.location == "record 12"


def test_vsb_truncated_mid_record(tmp_path):
    files = write_run(_raw(), tmp_path / "r.vs", "vs64")
    files[1].write_bytes(files[1].read_bytes()[:-5])
    with pytest.raises(RunFormatError, match=r"r\.vsb: record 24: .*not a whole number"):
        read_raw(files[0])


def test_missing_vsb_sibling(tmp_path):
    files = write_run(_raw(), tmp_path / "alone.vs", "vs32")
    files[1].unlink()
    with pytest.raises(RunFormatError, match=r"alone\.vs: missing sibling file 'alone\.vsb'"):
        read_raw(files[0])


def test_vs_uploaded_with_an_erd_bin_is_a_mismatched_pair(tmp_path):
    files = _pair(tmp_path)
    bin_ = write_run(_raw(), tmp_path / "e.erd", "erd")[1].read_bytes()
    with pytest.raises(RunFormatError, match=r"r\.vs: mismatched pair: e\.bin"):
        read_raw_files({"r.vs": files["r.vs"], "e.bin": bin_})


def test_invalid_json_names_line_and_column(tmp_path):
    files = _pair(tmp_path)
    broken = files["r.vs"].replace(b'"Units": "kN"', b'"Units": kN')
    with pytest.raises(RunFormatError) as info:
        read_raw_files({"r.vs": broken, "r.vsb": files["r.vsb"]})
    assert info.value.source == "r.vs" and info.value.location.startswith("line ")
    assert "not valid JSON" in str(info.value)


def test_channel_without_name(tmp_path):
    files = _pair(tmp_path)
    doc = json.loads(files["r.vs"])
    doc["VsChannelGroup"]["Channels"][1]["Name Aliases"] = []
    with pytest.raises(RunFormatError) as info:
        read_raw_files({"r.vs": json.dumps(doc).encode(), "r.vsb": files["r.vsb"]})
    assert info.value.location == "channel 2"


def test_duplicate_channel_name(tmp_path):
    files = _pair(tmp_path)
    doc = json.loads(files["r.vs"])
    doc["VsChannelGroup"]["Channels"][2]["Name Aliases"] = ["Vx"]
    with pytest.raises(RunFormatError) as info:
        read_raw_files({"r.vs": json.dumps(doc).encode(), "r.vsb": files["r.vsb"]})
    assert info.value.source == "r.vs" and info.value.location == "channel 3"
    assert "duplicate channel name 'Vx'" in str(info.value) and "channels 1 and 3" in str(info.value)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("XStep", 0.0, r"'XStep' is 0\.0; expected a positive time step"),
    ("XStep", "fast", r"'XStep' 'fast' / 'XStart' 1\.0: expected numbers"),
    ("XStart", "inf", r"'XStart' is inf; expected a finite start time"),
])
def test_bad_time_base_is_named(tmp_path, key, value, message):
    files = _pair(tmp_path)
    doc = json.loads(files["r.vs"])
    doc["VsChannelGroup"][key] = value
    with pytest.raises(RunFormatError, match=r"r\.vs: " + message):
        read_raw_files({"r.vs": json.dumps(doc).encode(), "r.vsb": files["r.vsb"]})


def test_upload_names_may_carry_client_paths(tmp_path):
    files = _pair(tmp_path)
    raw = read_raw_files({"C:\\runs\\r.vs": files["r.vs"], "C:\\runs\\r.vsb": files["r.vsb"]})
    assert raw.source == "r.vs"
