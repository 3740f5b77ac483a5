"""The real TruckSim / CarSim files in ../shared/samples parse, with their known counts and values.

See ../shared/samples/PROVENANCE.md for where each file comes from.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.errors import RunFormatError
from model.formats import detect_format, read_raw, read_raw_files, read_run

ERD = "erd-carsim2020"
VS = "vs-trucksim2020"
CSV = "csv-trucksim-excerpts"


@pytest.mark.parametrize(
    ("stem", "n_channels", "n_records"),
    [
        ("Run_138f1911_LastRun", 990, 805),
        ("Run_aa82f3f6_LastRun", 646, 1368),
        ("Run_099bc55d_2022-11-09_16.37.12", 2375, 187),
    ],
)
def test_erd_counts(samples_dir, stem, n_channels, n_records):
    raw = read_raw(samples_dir / ERD / f"{stem}.erd")
    assert raw.format == "erd"
    assert len(raw.names) == n_channels == len(set(raw.names))
    assert raw.data.shape == (n_records, n_channels)
    assert (samples_dir / ERD / f"{stem}.bin").stat().st_size == n_records * n_channels * 4
    np.testing.assert_allclose(np.diff(raw.time_s), 0.025, rtol=1e-9)
    for name, unit in [("Vx", "km/h"), ("Ax", "g"), ("Station", "m"), ("Xo", "m"), ("Pbk_Con", "MPa")]:
        assert raw.units[raw.column(name)] == unit
    for name in ["Bk_Pedal", "Fz_L1", "Fx_L1"]:
        assert raw.column(name) is not None


def test_run_138f1911_known_values(samples_dir):
    raw = read_raw(samples_dir / ERD / "Run_138f1911_LastRun.erd")
    assert raw.title.startswith("2. High Speed - Fail")
    vx = raw.data[:3, raw.column("Vx")]
    np.testing.assert_allclose(vx, [130.0, 129.911, 129.830], atol=6e-4)
    station = raw.data[:2, raw.column("Station")]
    np.testing.assert_allclose(station, [75.0, 75.902], atol=6e-4)
    assert raw.time_s[0] == 0.0


def test_run_138f1911_as_a_run_in_si(samples_dir):
    run = read_run(samples_dir / ERD / "Run_138f1911_LastRun.erd")
    np.testing.assert_allclose(run.speed_mps[0], 130.0 / 3.6, rtol=1e-6)
    assert run.speed_kmh == pytest.approx(130.0, abs=1e-3)  # from the speed channel
    assert run.metadata["accel_source"] == "channel"
    assert run.hitch_fx_N is None  # a CarSim car has no hitch
    with pytest.raises(RunFormatError, match=r"missing required channel 'Fx_H'.*closest channels"):
        run.require("hitch_fx")


def test_erd_name_records_differ_from_short_names(samples_dir):
    raw = read_raw(samples_dir / ERD / "Run_099bc55d_2022-11-09_16.37.12.erd")
    assert raw.column("Bk_Obj_10") == raw.column("Bk_Obj10")  # NAME and its SHORTNAM alias
    assert raw.long_names is not None and raw.long_names[0].startswith("Roll acc.")


@pytest.mark.parametrize(("stem", "n_records"), [("Road_23c243fd", 155), ("Road_e1aa556b", 1001)])
def test_vs_road_files(samples_dir, stem, n_records):
    vs, vsb = samples_dir / VS / f"{stem}.vs", samples_dir / VS / f"{stem}.vsb"
    raw = read_raw(vs)
    assert raw.format == "vs64"
    assert raw.data.shape == (n_records, 20)
    assert np.frombuffer(vsb.read_bytes()[:24], "<i4").tolist() == [1, 0, 0, 0, 8, 20]
    assert raw.names[:5] == ("Event", "FullStep", "ID_Event", "ID_Run", "Station")
    assert raw.units[raw.column("Station")] == "m"
    np.testing.assert_allclose(np.diff(raw.time_s), 0.04, rtol=1e-9)
    assert detect_format({vs.name: vs.read_bytes(), vsb.name: vsb.read_bytes()}) == "vs64"
    upload = read_raw_files({vs.name: vs.read_bytes(), vsb.name: vsb.read_bytes()})
    np.testing.assert_array_equal(upload.data, raw.data)
    assert upload.sha256 == raw.sha256


def test_vs_header_without_vsb_is_a_missing_sibling(samples_dir):
    with pytest.raises(RunFormatError) as info:
        read_raw(samples_dir / VS / "Run_9d3edc5f_Run.vs")
    assert info.value.source == "Run_9d3edc5f_Run.vs"
    assert "missing sibling file 'Run_9d3edc5f_Run.vsb'" in str(info.value)


@pytest.mark.parametrize(
    ("name", "fmt", "n_columns", "n_rows"),
    [
        ("native-csv-lcf-van_first-2-rows.csv", "csv-native", 102, 2),
        ("converted-csv-delivery-truck_first-1s.csv", "csv-converted", 4, 41),
        ("truck-trailer-2022_first-row.csv", "csv-converted", 157, 1),
    ],
)
def test_csv_excerpts(samples_dir, name, fmt, n_columns, n_rows):
    raw = read_raw(samples_dir / CSV / name)
    assert raw.format == fmt
    assert len(raw.names) + 1 == n_columns  # + Time
    assert raw.data.shape == (n_rows, n_columns - 1)
    assert raw.units == (None,) * (n_columns - 1)


def test_truck_trailer_excerpt_has_unit_2_channels(samples_dir):
    raw = read_raw(samples_dir / CSV / "truck-trailer-2022_first-row.csv")
    for name in ["Vx_2", "Ay_2", "Xo_2", "Yaw_2"]:
        assert raw.column(name) is not None, name


def test_native_excerpt_keeps_negative_zero(samples_dir):
    raw = read_raw(samples_dir / CSV / "native-csv-lcf-van_first-2-rows.csv")
    first = raw.data[0, raw.column("Alpha_L1i")]
    assert first == 0.0 and np.signbit(first)


def test_tab_dictionary_is_an_unknown_format(samples_dir):
    with pytest.raises(RunFormatError) as info:
        read_raw(samples_dir / ERD / "Run_099bc55d_Run_out_tab.txt")
    assert info.value.source == "Run_099bc55d_Run_out_tab.txt"
    assert "unknown format" in str(info.value) and "tab-separated" in str(info.value)


def test_every_sample_file_is_accounted_for(samples_dir):
    """A new file in samples/ should get its own assertions above."""
    known = {
        f"{ERD}/Run_138f1911_LastRun.erd", f"{ERD}/Run_138f1911_LastRun.bin",
        f"{ERD}/Run_aa82f3f6_LastRun.erd", f"{ERD}/Run_aa82f3f6_LastRun.bin",
        f"{ERD}/Run_099bc55d_2022-11-09_16.37.12.erd", f"{ERD}/Run_099bc55d_2022-11-09_16.37.12.bin",
        f"{ERD}/Run_099bc55d_Run_out_tab.txt",
        f"{VS}/Road_23c243fd.vs", f"{VS}/Road_23c243fd.vsb", f"{VS}/Road_e1aa556b.vs",
        f"{VS}/Road_e1aa556b.vsb", f"{VS}/Run_9d3edc5f_Run.vs",
        f"{CSV}/native-csv-lcf-van_first-2-rows.csv", f"{CSV}/converted-csv-delivery-truck_first-1s.csv",
        f"{CSV}/truck-trailer-2022_first-row.csv",
    }
    found = {p.relative_to(samples_dir).as_posix() for p in samples_dir.rglob("*") if p.is_file()}
    assert found - {"PROVENANCE.md", "SHA256SUMS"} == known
