"""CSV: both writers' number formats byte for byte, detection by content, and every bad row."""

from __future__ import annotations

import numpy as np
import pytest

from model.errors import RunFormatError
from model.formats import detect_format, read_raw, read_raw_files, write_run
from model.formats.csv import format_csv, parse_csv, sniff_csv
from model.run import RawRun


def _raw(n: int = 20, names=("Vx", "Ax", "Fx_H")) -> RawRun:
    rng = np.random.default_rng(7)
    data = rng.normal(size=(n, len(names))) * np.array([30.0, 0.3, 5e4])[: len(names)]
    data[0, 0] = -0.0
    data[1, 1] = 1.5e-33
    return RawRun(source="mem", format="memory", names=tuple(names), units=(None,) * len(names),
                  data=data, time_s=np.arange(n) * 0.025)


def test_native_writer_prints_percent_13g_joined_by_comma_blank():
    raw = _raw()
    lines = format_csv(raw, "csv-native").decode().splitlines()
    assert lines[0] == "Time,Vx,Ax,Fx_H"
    expected = ", ".join("%.13g" % v for v in [raw.time_s[2], *raw.data[2]])  # noqa: UP031 (the solver's C format)
    assert lines[3] == expected
    assert lines[1].split(", ")[1] == "-0"


def test_converted_writer_pads_to_13_and_rounds_channels_to_float32():
    raw = _raw()
    lines = format_csv(raw, "csv-converted").decode().splitlines()
    cells = lines[3].split(", ")
    assert cells[0] == "%13.12g" % raw.time_s[2]  # time from double: 0.05, not 0.0500000007451  # noqa: UP031
    assert cells[0] == "         0.05"
    assert cells[1] == "%13.12g" % float(np.float32(raw.data[2, 0]))  # noqa: UP031
    assert all(len(c) >= 13 for c in cells)
    assert lines[1].split(", ")[1].strip() == "-0"


@pytest.mark.parametrize("fmt", ["csv-native", "csv-converted"])
def test_round_trip(tmp_path, fmt):
    raw = _raw()
    files = write_run(raw, tmp_path / "run.csv", fmt)
    assert files == [tmp_path / "run.csv"]
    back = read_raw(files[0])
    assert back.format == fmt
    assert back.names == raw.names
    assert back.units == (None, None, None)
    np.testing.assert_allclose(back.time_s, raw.time_s, rtol=1e-12, atol=1e-15)
    if fmt == "csv-native":
        np.testing.assert_allclose(back.data, raw.data, rtol=1e-12, atol=0)
    else:
        np.testing.assert_allclose(back.data, raw.data.astype(np.float32), rtol=1e-11, atol=0)
    assert np.signbit(back.data[0, 0]) and back.data[0, 0] == 0.0  # -0 survives
    assert back.sha256 and len(back.sha256) == 64


def test_detected_by_content_not_extension(tmp_path):
    raw = _raw()
    path = tmp_path / "odd_name.dat"
    write_run(raw, path, "csv-converted")
    assert read_raw(path).format == "csv-converted"
    assert detect_format({"x.txt": path.read_bytes()}) == "csv-converted"
    assert detect_format({"y.csv": format_csv(raw, "csv-native")}) == "csv-native"


def test_windows_line_endings_read_the_same():
    text = format_csv(_raw(), "csv-native")
    a = parse_csv(text, "a.csv")
    b = parse_csv(text.replace(b"\n", b"\r\n"), "b.csv")
    assert a.names == b.names
    np.testing.assert_array_equal(a.data, b.data)


def test_a_byte_order_mark_before_the_header_is_not_part_of_the_first_name():
    # a spreadsheet's "CSV UTF-8" starts with one; the first column is still 'Time'
    text = format_csv(_raw(), "csv-native")
    a = parse_csv(text, "a.csv")
    b = read_raw_files({"b.csv": b"\xef\xbb\xbf" + text})
    assert b.format == "csv-native" and b.names == a.names
    np.testing.assert_array_equal(b.time_s, a.time_s)
    np.testing.assert_array_equal(b.data, a.data)


def test_time_column_need_not_be_first():
    data = b"Vx,Time\n80, 0\n79.5, 0.025\n"
    raw = parse_csv(data, "t.csv")
    assert raw.names == ("Vx",)
    np.testing.assert_array_equal(raw.time_s, [0.0, 0.025])
    np.testing.assert_array_equal(raw.data[:, 0], [80.0, 79.5])


def _bad(text: str) -> RunFormatError:
    with pytest.raises(RunFormatError) as info:
        read_raw_files({"bad.csv": text.encode()})
    return info.value


def test_ragged_row_names_its_line():
    err = _bad("Time,Vx,Ax\n0, 1, 2\n0.025, 1, 2\n0.05, 1\n0.075, 1, 2\n")
    assert err.source == "bad.csv"
    assert err.location == "line 4"
    assert "2 cells" in str(err) and "3 columns" in str(err)


def test_row_with_too_many_cells_names_its_line():
    err = _bad("Time,Vx\n0, 1\n0.025, 1, 7\n")
    assert "bad.csv: line 3" in str(err)


def test_non_numeric_cell_names_line_and_column():
    err = _bad("Time,Vx,Ax\n0, 1, 2\n0.025, 1, 2\n0.05, 1, oops\n")
    assert err.location == "line 4, column 3"
    assert "'oops'" in str(err) and "'Ax'" in str(err)


def test_empty_cell_is_reported_like_a_non_number():
    err = _bad("Time,Vx,Ax\n0, 1, 2\n0.025, , 2\n")
    assert err.location == "line 3, column 2"


def test_empty_file():
    with pytest.raises(RunFormatError, match=r"empty\.csv: empty file"):
        read_raw_files({"empty.csv": b""})


def test_header_only():
    err = _bad("Time,Vx,Ax\n")
    assert "no data rows" in str(err) and err.source == "bad.csv"


def test_blank_header_name():
    err = _bad("Time,Vx,\n0, 1, 2\n")
    assert err.location == "line 1" and "blank channel name in the header, column 3" in str(err)


def test_duplicate_channel_name_names_both_columns():
    err = _bad("Time,Vx,Ax,Vx\n0, 1, 2, 3\n0.025, 1, 2, 3\n")
    assert err.source == "bad.csv" and err.location == "line 1"
    assert "duplicate channel name 'Vx'" in str(err) and "columns 2 and 4" in str(err)


def test_second_time_column_is_a_duplicate():
    err = _bad("Time,Vx,time\n0, 1, 0\n0.025, 1, 0.025\n")
    assert err.location == "line 1" and "duplicate channel name 'time'" in str(err)
    assert "columns 1 and 3" in str(err)


def test_no_time_column():
    err = _bad("Vx,Ax\n1, 2\n3, 4\n")
    assert "no 'Time' column" in str(err) and err.location == "line 1"


def test_sniff_rejects_tab_text_and_headerless_numbers():
    assert sniff_csv(b"Keyword\tUnits\nVx\tkm/h\n") is None
    assert sniff_csv(b"0, 1, 2\n0.025, 1, 2\n") is None
    assert sniff_csv(b"Time,Vx\n0, 1\n") == "csv-native"
    assert sniff_csv(b"Time,Vx\n            0,             1\n") == "csv-converted"
