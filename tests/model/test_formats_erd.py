"""ERD: header grammar (fixed widths, &1000 continuations, NAME present or absent, XSTART), .bin layout."""

from __future__ import annotations

import numpy as np
import pytest

from model.errors import RunFormatError
from model.formats import detect_format, read_raw, read_raw_files, read_run, write_run
from model.formats.erd import LINE_WIDTH, format_erd_header
from model.run import RawRun


def _raw(names, units=None, n=30, t0=0.0, dt=0.025, title="ERD test") -> RawRun:
    rng = np.random.default_rng(3)
    data = rng.normal(size=(n, len(names))) * 100.0
    return RawRun(source="mem", format="memory", names=tuple(names),
                  units=tuple(units) if units else ("N",) * len(names),
                  data=data, time_s=t0 + np.arange(n) * dt, title=title)


def _lines(raw: RawRun) -> list[str]:
    return format_erd_header(raw).decode("latin-1").splitlines()


def test_round_trip_float32_with_nonzero_xstart(tmp_path):
    raw = _raw(["Vx", "Ax", "Fx_H", "Pbk_Con"], ["km/h", "g", "N", "MPa"], t0=2.5)
    files = write_run(raw, tmp_path / "run.erd", "erd")
    assert files == [tmp_path / "run.erd", tmp_path / "run.bin"]
    assert (tmp_path / "run.bin").stat().st_size == 30 * 4 * 4
    back = read_raw(files[0])
    assert back.format == "erd"
    assert back.names == raw.names and back.units == raw.units
    assert back.title == "ERD test"
    np.testing.assert_array_equal(back.data, raw.data.astype(np.float32))
    np.testing.assert_allclose(back.time_s, raw.time_s, rtol=0, atol=1e-12)
    assert back.time_s[0] == 2.5
    assert detect_format({f.name: f.read_bytes() for f in files}) == "erd"


def test_long_records_continue_on_ampersand_1000_lines(tmp_path):
    names = [f"Ch{j:06d}" for j in range(300)]  # exactly 8 characters: neighbours touch
    raw = _raw(names)
    lines = _lines(raw)
    assert max(len(line) for line in lines) <= LINE_WIDTH
    short = next(i for i, line in enumerate(lines) if line.startswith("SHORTNAM"))
    assert len(lines[short]) == LINE_WIDTH
    assert lines[short + 1].startswith("&1000   ") and lines[short + 2].startswith("&1000   ")
    assert "Ch000010Ch000011" in "".join(lines)  # fields touch: the reader must slice by width
    assert not any(line.startswith("NAME") for line in lines)  # no name longer than 8
    files = write_run(raw, tmp_path / "wide.erd", "erd")
    back = read_raw(files[0])
    assert back.names == tuple(names)
    np.testing.assert_array_equal(back.data, raw.data.astype(np.float32))


def test_name_record_written_and_read_when_a_name_is_longer_than_8(tmp_path):
    raw = _raw(["Fx_H", "Bk_Obj_10", "GPS_Altitude", "Bk_Obj_11"])
    lines = _lines(raw)
    name_line = next(line for line in lines if line.startswith("NAME"))
    assert name_line[8:].startswith(" " * (32 - len("Fx_H")) + "Fx_H")  # right-justified in 32
    short_line = next(line for line in lines if line.startswith("SHORTNAM"))
    assert len(set(short_line[8 + 8 * j: 16 + 8 * j] for j in range(4))) == 4  # unique aliases
    back = read_raw(write_run(raw, tmp_path / "long.erd", "erd")[0])
    assert back.names == raw.names
    assert back.column(back.aliases[1][0]) == 1  # the 8-character alias finds the channel too


def test_header_with_trimmed_trailing_blanks_still_reads(tmp_path):
    raw = _raw(["A", "B", "Vx"], ["N", "", "km/h"])
    text = "\n".join(line.rstrip() for line in _lines(raw)) + "\n"
    (tmp_path / "t.erd").write_text(text)
    write_run(raw, tmp_path / "x.erd", "erd")
    (tmp_path / "t.bin").write_bytes((tmp_path / "x.bin").read_bytes())
    back = read_raw(tmp_path / "t.erd")
    assert back.names == ("A", "B", "Vx")
    assert back.units == ("N", None, "km/h")


def test_header_after_a_byte_order_mark_still_reads(tmp_path):
    raw = _raw(["Vx", "Fx_H"], ["km/h", "N"])
    files = write_run(raw, tmp_path / "r.erd", "erd")
    files[0].write_bytes(b"\xef\xbb\xbf" + files[0].read_bytes())
    back = read_raw(files[0])
    assert back.format == "erd" and back.names == raw.names and back.units == raw.units
    np.testing.assert_array_equal(back.data, raw.data.astype(np.float32))


def test_units_from_unitsnam_are_converted(tmp_path):
    n = 40
    t = np.arange(n) * 0.025
    raw = RawRun("mem", "memory", ("Vx", "Fx_H", "Pbk_Con"), ("m/s", "kN", "bar"),
                 np.column_stack([np.full(n, 20.0), np.full(n, -50.0), np.linspace(0, 8, n)]), t)
    run = read_run(write_run(raw, tmp_path / "u.erd", "erd")[0])
    np.testing.assert_allclose(run.speed_mps, 20.0)
    np.testing.assert_allclose(run.hitch_fx_N, -50_000.0)
    np.testing.assert_allclose(run.brake_MPa[-1], 0.8)


def test_bin_size_not_a_whole_number_of_records(tmp_path):
    files = write_run(_raw(["Vx", "Ax"]), tmp_path / "r.erd", "erd")
    files[1].write_bytes(files[1].read_bytes()[:-3])
    with pytest.raises(RunFormatError) as info:
        read_raw(files[0])
    assert info.value.source == "r.bin"
    assert info.value.location == "record 29"
    assert "not a whole number of 8-byte records" in str(info.value)


def test_missing_bin_sibling(tmp_path):
    files = write_run(_raw(["Vx"]), tmp_path / "lonely.erd", "erd")
    files[1].unlink()
    with pytest.raises(RunFormatError, match=r"lonely\.erd: missing sibling file 'lonely\.bin'"):
        read_raw(files[0])
    with pytest.raises(RunFormatError, match=r"lonely\.erd: missing sibling file 'lonely\.bin'"):
        read_raw_files({"lonely.erd": files[0].read_bytes()})


def test_bin_given_alone_reads_through_its_header(tmp_path):
    files = write_run(_raw(["Vx"]), tmp_path / "pair.erd", "erd")
    assert read_raw(files[1]).names == ("Vx",)


def test_field_count_disagreeing_with_nchan_names_the_line(tmp_path):
    files = write_run(_raw(["Vx", "Ax", "Fx_H"]), tmp_path / "r.erd", "erd")
    text = files[0].read_text().replace("3, -1, -1, 12,", "4, -1, -1, 16,")
    files[0].write_text(text + "UNITSNAMN       N       N       N       N       N       \n")
    with pytest.raises(RunFormatError) as info:
        read_raw(files[0])
    assert info.value.source == "r.erd" and info.value.location.startswith("line ")
    assert "SHORTNAM" in str(info.value) and "NCHAN" in str(info.value)


def test_fixed_width_record_longer_than_nchan_fields(tmp_path):
    files = write_run(_raw(["Vx", "Ax", "Fx_H"]), tmp_path / "r.erd", "erd")
    text = files[0].read_text().replace("3, -1, -1, 12,", "2, -1, -1, 8,")
    files[0].write_text(text)
    with pytest.raises(RunFormatError) as info:
        read_raw(files[0])
    assert "SHORTNAM record holds 3 fields of 8 characters" in str(info.value)
    assert info.value.location == "line 4"


def test_bad_second_line(tmp_path):
    files = write_run(_raw(["Vx"]), tmp_path / "r.erd", "erd")
    lines = files[0].read_text().splitlines()
    lines[1] = "one, two"
    files[0].write_text("\n".join(lines) + "\n")
    with pytest.raises(RunFormatError) as info:
        read_raw(files[0])
    assert info.value.location == "line 2" and "NCHAN" in str(info.value)


def test_no_channels(tmp_path):
    files = write_run(_raw(["Vx"]), tmp_path / "r.erd", "erd")
    files[0].write_text(files[0].read_text().replace("1, -1, -1, 4,", "0, -1, -1, 0,"))
    with pytest.raises(RunFormatError, match=r"r\.erd: line 2: NCHAN is 0; expected at least one"):
        read_raw(files[0])


def test_recbytes_not_four_per_channel(tmp_path):
    files = write_run(_raw(["Vx", "Ax"]), tmp_path / "r.erd", "erd")
    files[0].write_text(files[0].read_text().replace("2, -1, -1, 8,", "2, -1, -1, 10,"))
    with pytest.raises(RunFormatError, match=r"r\.erd: line 2: RECBYTES 10"):
        read_raw(files[0])


def test_erd_uploaded_with_a_vsb_is_a_mismatched_pair(tmp_path):
    raw = _raw(["Vx"])
    erd = write_run(raw, tmp_path / "a.erd", "erd")[0]
    vsb = write_run(raw, tmp_path / "b.vs", "vs32")[1]
    with pytest.raises(RunFormatError, match=r"a\.erd: mismatched pair: b\.vsb is a VS binary"):
        read_raw_files({"a.erd": erd.read_bytes(), "b.vsb": vsb.read_bytes()})


def test_duplicate_channel_name_names_the_record(tmp_path):
    files = write_run(_raw(["Vx", "Ax", "Fx_H"]), tmp_path / "r.erd", "erd")
    header = files[0].read_text()
    files[0].write_text(header.replace("Fx_H    ", "Vx      ", 1))
    with pytest.raises(RunFormatError) as info:
        read_raw(files[0])
    short_line = next(k for k, line in enumerate(header.splitlines(), start=1)
                      if line.startswith("SHORTNAM"))
    assert info.value.source == "r.erd" and info.value.location == f"line {short_line}"
    assert "duplicate channel name 'Vx'" in str(info.value) and "channels 1 and 3" in str(info.value)


def test_duplicate_full_name_in_the_name_record(tmp_path):
    files = write_run(_raw(["GPS_Altitude", "Fx_H", "GPS_Latitude"]), tmp_path / "r.erd", "erd")
    files[0].write_text(files[0].read_text().replace("GPS_Latitude", "GPS_Altitude"))
    with pytest.raises(RunFormatError, match=r"r\.erd: line \d+: duplicate channel name "
                                             r"'GPS_Altitude' in the NAME record \(channels 1 and 3"):
        read_raw(files[0])
