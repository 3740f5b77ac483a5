"""MAT v5: one variable per channel and ``Time`` (layout inferred, see model/formats/mat.py)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import scipy.io

from model.errors import RunFormatError
from model.formats import detect_format, read_raw, read_raw_files, write_run
from model.run import RawRun


def _raw() -> RawRun:
    rng = np.random.default_rng(5)
    return RawRun(source="mem", format="memory", names=("Vx", "Ax", "Fx_H"), units=(None,) * 3,
                  data=rng.normal(size=(30, 3)), time_s=0.5 + np.arange(30) * 0.025)


def _mat(variables) -> bytes:
    buf = io.BytesIO()
    scipy.io.savemat(buf, variables, format="5", oned_as="column")
    return buf.getvalue()


def test_round_trip_is_exact(tmp_path):
    raw = _raw()
    files = write_run(raw, tmp_path / "r.mat", "mat")
    assert files[0].read_bytes()[:19] == b"MATLAB 5.0 MAT-file"
    back = read_raw(files[0])
    assert back.format == "mat" and back.names == raw.names and back.units == (None,) * 3
    np.testing.assert_array_equal(back.data, raw.data)
    np.testing.assert_array_equal(back.time_s, raw.time_s)
    assert detect_format({"r.mat": files[0].read_bytes()}) == "mat"


def test_row_vectors_and_non_numeric_variables():
    t = np.arange(12) * 0.1
    data = _mat({"Time": t.reshape(1, -1), "Vx": np.full((1, 12), 80.0), "Title": "a run"})
    raw = read_raw_files({"x.mat": data})
    assert raw.names == ("Vx",)
    np.testing.assert_array_equal(raw.time_s, t)


def test_no_time_variable():
    with pytest.raises(RunFormatError, match=r"x\.mat: no 'Time' variable"):
        read_raw_files({"x.mat": _mat({"Vx": np.ones(5)})})


def test_channel_length_disagreeing_with_time():
    data = _mat({"Time": np.arange(5.0), "Vx": np.ones(4)})
    with pytest.raises(RunFormatError) as info:
        read_raw_files({"x.mat": data})
    assert info.value.location == "variable 'Vx'" and "4 values" in str(info.value)


def test_matrix_variable_is_not_a_channel():
    data = _mat({"Time": np.arange(5.0), "M": np.ones((5, 2))})
    with pytest.raises(RunFormatError, match=r"variable 'M' is a 5x2 array"):
        read_raw_files({"x.mat": data})


def test_matlab_73_is_refused_with_advice():
    data = b"MATLAB 7.3 MAT-file, Platform: GLNXA64" + b" " * 90 + b"\x00" * 400
    with pytest.raises(RunFormatError, match=r"x\.mat: MATLAB 7\.3 .*-v7"):
        read_raw_files({"x.mat": data})


def test_name_that_cannot_be_a_variable_is_refused_by_the_writer(tmp_path):
    raw = RawRun("m", "memory", ("1bad",), (None,), np.zeros((3, 1)), np.arange(3.0))
    with pytest.raises(ValueError, match="MATLAB variable"):
        write_run(raw, tmp_path / "x.mat", "mat")
