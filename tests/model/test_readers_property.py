"""Property tests of every reader: runs written by hitchfit's writers read back exactly, and the same
files mutated (truncated, bytes flipped, header numbers changed) raise nothing but RunFormatError.

The entry points are the ones an upload goes through: :func:`detect_format`, :func:`read_raw_files`
and :func:`read_run_files`. "Exact" means exact with respect to what the format stores: a float32
format stores float32 values, the solver's CSV 13 significant digits, the converter's CSV float32
values printed with 12 digits (and time with 12 digits), ERD and VS a time base ``start + i * step``.

Example counts come from the hypothesis profile (tests/conftest.py): small by default, more with
``HITCHFIT_HYPOTHESIS_PROFILE=slow``.
"""

from __future__ import annotations

import contextlib
import io
import re
import struct
import tempfile
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from model.errors import RunFormatError
from model.formats import FORMATS, detect_format, read_raw_files, read_run_files, write_run
from model.formats.erd import implicit_time_step
from model.run import DEFAULT_CHANNELS, RawRun

_SUFFIX = {"csv-native": ".csv", "csv-converted": ".csv", "erd": ".erd", "vs32": ".vs",
           "vs64": ".vs", "mat": ".mat", "mdf4": ".mf4"}
_FLOAT32 = {"csv-converted", "erd", "vs32"}
_HAS_UNITS = {"erd", "vs32", "vs64", "mdf4"}
_UNITS = ["km/h", "m/s", "g", "m/s2", "N", "kN", "MPa", "bar", "m", "mm", "s", "deg", "rad", "-"]

# names every format can carry (a MATLAB variable, an ERD field, a CSV column), TruckSim's own
# channel names among them so that the runs also exercise build_run's roles
_NAME = st.one_of(
    st.sampled_from(sorted(DEFAULT_CHANNELS.values())),
    st.from_regex(r"[A-Za-z][A-Za-z0-9_]{0,20}", fullmatch=True),
).filter(lambda s: s.lower() != "time")


@st.composite
def raw_runs(draw: st.DrawFn, fmt: str) -> RawRun:
    """A run ``fmt``'s writer can write: random channels, units, length, time base and values."""
    names = draw(st.lists(_NAME, min_size=1, max_size=12, unique=True))
    n = draw(st.integers(min_value=1 if fmt in ("csv-native", "csv-converted", "mat") else 2,
                         max_value=60))
    # the converter's files start at t = 0: its right-justified time cell is what tells them apart
    t0 = 0.0 if fmt == "csv-converted" else draw(st.floats(-1e4, 1e4, allow_subnormal=False))
    dt = draw(st.floats(1e-4, 10.0))
    width = 32 if fmt in _FLOAT32 else 64
    values = st.floats(width=width, allow_nan=True, allow_infinity=True)
    data = draw(hnp.arrays(np.float64, (n, len(names)), elements=values))
    if fmt in _HAS_UNITS:
        units = tuple(draw(st.lists(st.one_of(st.none(), st.sampled_from(_UNITS)),
                                    min_size=len(names), max_size=len(names))))
    else:
        units = (None,) * len(names)  # CSV and MAT carry no units
    title = ""
    if fmt in ("erd", "vs32", "vs64"):
        # long enough now and then for the ERD's &1000 continuation lines
        title = draw(st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=30)).strip()
        title += "T" * draw(st.sampled_from([0, 0, 0, 995, 2100]))
    return RawRun(source="mem", format="memory", names=tuple(names), units=units, data=data,
                  time_s=t0 + np.arange(n) * dt, title=title)


def _write(raw: RawRun, fmt: str) -> dict[str, bytes]:
    """The files ``fmt``'s writer makes for ``raw``, name -> bytes, primary first."""
    with tempfile.TemporaryDirectory() as tmp:
        paths = write_run(raw, Path(tmp) / f"run{_SUFFIX[fmt]}", fmt)
        return {p.name: p.read_bytes() for p in paths}


def _expected_values(raw: RawRun, fmt: str) -> tuple[np.ndarray, np.ndarray]:
    """``(data, time_s)`` as ``fmt`` stores them."""
    data, t = raw.data, raw.time_s
    if fmt in _FLOAT32:
        data = data.astype(np.float32).astype(np.float64)
    if fmt == "csv-native":
        data = np.vectorize(lambda x: float(f"{x:.13g}"), otypes=[np.float64])(data)
        t = np.array([float(f"{x:.13g}") for x in t])
    elif fmt == "csv-converted":
        data = np.vectorize(lambda x: float(f"{x:13.12g}"), otypes=[np.float64])(data)
        t = np.array([float(f"{x:13.12g}") for x in t])
    elif fmt in ("erd", "vs32", "vs64"):
        t0, dt = implicit_time_step(t, fmt)
        t = t0 + np.arange(t.shape[0]) * dt
    return data, t


@pytest.mark.parametrize("fmt", FORMATS)
@given(data=st.data())
def test_round_trip_is_exact(fmt, data):
    raw = data.draw(raw_runs(fmt))
    files = _write(raw, fmt)
    assert detect_format(files) == fmt
    back = read_raw_files(files)
    assert back.format == fmt
    assert back.names == raw.names
    if fmt in _HAS_UNITS:
        assert back.units == raw.units
        assert back.title == raw.title
    else:
        assert back.units == (None,) * len(raw.names)
    want_data, want_time = _expected_values(raw, fmt)
    np.testing.assert_array_equal(back.data, want_data)
    np.testing.assert_array_equal(back.time_s, want_time)


# --- mutations -------------------------------------------------------------------------------

_HOSTILE_NUMBERS = [b"0", b"-1", b"1", b"2", b"3", b"4", b"8", b"-0", b"0.0", b"65536",
                    b"2147483647", b"2147483648", b"-2147483649", b"4294967296",
                    b"99999999999999999999", b"1000000000000", b"1e308", b"-1e308", b"1e999",
                    b"nan", b"inf", b"-inf", b"1e-320", b"", b"x"]
_HOSTILE_WORDS = [0, 1, -1, 2, 4, 8, 16, 2**31 - 1, -(2**31), 2**24, 1000000, 0x7FF00000]
_NUMBER = re.compile(rb"-?\d+(?:\.\d*)?(?:[eE][+-]?\d+)?")


@st.composite
def mutations(draw: st.DrawFn, blob: bytes) -> bytes:
    """``blob`` changed once to a few times: cut, bytes flipped or inserted or removed, a number in
    its text replaced by a hostile one, a 32-bit word of its binary overwritten."""
    out = bytearray(blob)
    for _ in range(draw(st.integers(1, 3))):
        kind = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "number", "word"]))
        size = len(out)
        if kind == "truncate":
            del out[draw(st.integers(0, size)):]
        elif kind == "flip" and size:
            i = draw(st.integers(0, size - 1))
            out[i] ^= draw(st.integers(1, 255))
        elif kind == "insert":
            i = draw(st.integers(0, size))
            out[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif kind == "delete" and size:
            i = draw(st.integers(0, size - 1))
            del out[i:i + draw(st.integers(1, 16))]
        elif kind == "number":
            # header numbers sit near the start: look there first
            found = list(_NUMBER.finditer(bytes(out[:4096])))
            if found:
                m = draw(st.sampled_from(found))
                new = draw(st.one_of(st.sampled_from(_HOSTILE_NUMBERS),
                                     st.integers(-(10**12), 10**12).map(lambda k: str(k).encode())))
                out[m.start():m.end()] = new
        elif kind == "word" and size >= 4:
            i = 4 * draw(st.integers(0, min(size // 4 - 1, 63)))
            word = draw(st.one_of(st.sampled_from(_HOSTILE_WORDS), st.integers(-(2**31), 2**31 - 1)))
            out[i:i + 4] = int(word).to_bytes(4, "little", signed=True)
    return bytes(out)


def _read_everything(files: dict[str, bytes]) -> None:
    """What an upload does with its files; only RunFormatError may come out."""
    for step in (detect_format, read_raw_files, read_run_files):
        with contextlib.suppress(RunFormatError):
            step(files)


@pytest.mark.parametrize("fmt", FORMATS)
@given(data=st.data())
def test_mutated_files_raise_only_run_format_error(fmt, data):
    raw = data.draw(raw_runs(fmt))
    files = _write(raw, fmt)
    target = data.draw(st.sampled_from(sorted(files)))
    mutated = data.draw(mutations(files[target]))
    assume(mutated != files[target])
    _read_everything({**files, target: mutated})


@given(blob=st.binary(max_size=300), prefix=st.sampled_from(
    [b"", b"ERDFILEV2.00\n", b"MATLAB 5.0 MAT-file", b'{"VsChannelGroup": ', b"Time,Vx\n",
     b"\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x00\x04\x00\x00\x00"]))
def test_arbitrary_bytes_raise_only_run_format_error(blob, prefix):
    _read_everything({"x.csv": prefix + blob})
    _read_everything({"x.erd": b"ERDFILEV2.00\n1, -1, -1, 4, 1, 0.025\nSHORTNAM Vx\nEND\n",
                      "x.bin": prefix + blob})
    _read_everything({"x.vs": b'{"VsChannelGroup": {"XStep": 0.025, "Channels": '
                              b'[{"Name Aliases": ["Vx"]}]}}', "x.vsb": prefix + blob})


# --- regressions: inputs the properties above found --------------------------------------------

def test_erd_data_that_reads_as_a_csv_header_is_still_the_data_file():
    # float32 bytes 1e 2c e5 2a: a comma, no newline, "names" of latin-1 letters: a CSV to the sniffer
    value = float(np.frombuffer(b"\x1e,\xe5*", "<f4")[0])
    raw = RawRun("mem", "memory", ("Ax",), (None,), np.full((2, 1), value), np.arange(2.0))
    files = _write(raw, "erd")
    assert files["run.bin"] == b"\x1e,\xe5*" * 2
    assert detect_format(files) == "erd"
    assert read_raw_files(files).data[0, 0] == value


def _mat(variables: dict, **kwargs) -> bytes:
    buf = io.BytesIO()
    scipy.io.savemat(buf, variables, format="5", oned_as="column", **kwargs)
    return buf.getvalue()


def test_mat_array_whose_part_runs_past_it_is_refused_not_a_segfault():
    # what the mutations found, rebuilt: in the third array the name and real-part tags became one
    # 128-byte "name", the array claims 8 bytes more than it holds, another array follows; scipy's
    # loadmat then reads an array as numeric data and the process dies (SIGSEGV)
    b = bytearray(_mat({"Time": np.arange(16) * 0.1, "Vx": np.ones(16), "Ax": np.ones(16)}))
    third = 128 + 2 * (8 + 176)
    b[third + 40:third + 56] = struct.pack("<II", 1, 128)
    struct.pack_into("<I", b, third + 4, 184)
    b += b[128:128 + 8 + 176]
    with pytest.raises(RunFormatError, match=r"x\.mat: byte 672: corrupt MAT file: element of 176 "
                                             r"bytes runs past the end of its parent"):
        read_raw_files({"x.mat": bytes(b)})


@pytest.mark.parametrize("compress", [False, True])
def test_mat_check_passes_what_scipy_writes(compress):
    variables = {"Time": np.arange(5.0), "Vx": np.arange(5.0) * 2, "Flag": np.ones(5, dtype=bool),
                 "N": np.arange(5, dtype=np.int16), "Title": "a run",
                 "Cells": np.array([[1.0, "x"]], dtype=object), "S": {"a": 1.0, "b": "two"},
                 "Z": np.arange(5) * (1 + 1j)}
    raw = read_raw_files({"x.mat": _mat(variables, do_compression=compress)})
    assert raw.names == ("Vx", "Flag", "N")
    np.testing.assert_array_equal(raw.data[:, 0], np.arange(5.0) * 2)


def test_erd_nchan_beyond_the_data_file_is_refused_before_slicing_names():
    # NCHAN 10**12 with a matching RECBYTES: the SHORTNAM record was padded to 8 * 10**12
    # characters (MemoryError) before the .bin was looked at
    n = 10**12
    header = b"ERDFILEV2.00\n%d, -1, -1, %d, 1, 0.025\nSHORTNAMVx\nEND\n" % (n, 4 * n)
    with pytest.raises(RunFormatError, match=r"r\.bin: record 0: 8 data bytes are not a whole "
                                             r"number of 4000000000000-byte records"):
        read_raw_files({"r.erd": header, "r.bin": bytes(8)})


@pytest.mark.parametrize("fmt", ["erd", "vs32"])
def test_a_signalling_nan_in_float32_data_reads_as_nan_without_a_warning(fmt):
    # float32 bytes 01 00 80 7f: converting them to float64 raised numpy's "invalid value
    # encountered in cast" (an exception wherever warnings are errors, a log line per upload else)
    raw = RawRun("mem", "memory", ("Vx",), ("km/h",), np.zeros((12, 1)), np.arange(12.0))
    files = _write(raw, fmt)
    data_name = next(n for n in files if n.endswith((".bin", ".vsb")))
    files[data_name] = files[data_name][: len(files[data_name]) - 8] + b"\x01\x00\x80\x7f" * 2
    assert np.isnan(read_raw_files(files).data[-2:]).all()
    with pytest.raises(RunFormatError, match="NaN or inf"):
        read_run_files(files)


@pytest.mark.parametrize(("fmt", "changes"), [
    ("erd", [(b"1, 1.000000\n", b"1, 1e308\n")]),
    ("vs64", [(b'"XStep": 1.0', b'"XStep": 1e308')]),
    ("vs32", [(b'"XStart": 0.0', b'"XStart": 1.7e308'), (b'"XUnits": "s"', b'"XUnits": "min"')]),
])
def test_a_time_step_that_overflows_the_time_base_is_refused(fmt, changes):
    # ERD line 2 '3, -1, -1, 12, 1, 1e308' (DT) with three records: time 2e308 overflowed to inf
    # with numpy's "overflow encountered in multiply"
    raw = RawRun("mem", "memory", ("Ax", "Ax_2", "Fx_H"), (None,) * 3, np.zeros((3, 3)),
                 np.arange(3.0))
    files = _write(raw, fmt)
    header = next(iter(files))
    for old, new in changes:
        assert old in files[header]
        files[header] = files[header].replace(old, new)
    with pytest.raises(RunFormatError, match=r"the time of record \d, .* is beyond floating point "
                                             r"range"):
        read_raw_files(files)
