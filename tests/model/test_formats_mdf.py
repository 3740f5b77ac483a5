"""ASAM MDF runs: files written with asammdf from the reference simulator's runs, read back.

The logger-like files have two channel groups: load cells and brake pressure at 100 Hz, CAN speed
and acceleration at 25 Hz, under the logger's own names and units (kN, bar, km/h, m/s, m/s^2, g).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from model.errors import RunFormatError
from model.formats import (
    detect_format,
    expand_inputs,
    read_raw,
    read_run,
    read_run_files,
    write_run,
)
from model.formats.mdf import MdfGroup, write_mdf, write_mdf_groups
from model.reference import simulate_braking
from model.run import build_run
from model.units import G0
from optim.fit import FitOptions, fit_runs

INTERVAL_S = 0.01
DECIMATE = 4  # the CAN group: every 4th sample, 25 Hz
LOGGER_MAP = {
    "hitch_fx": "KingpinFx", "hitch_fz": "KingpinFz", "brake": "BrakeP", "speed": "VehSpd",
    "accel": "AccX", "trailer_speed": "TrlSpd", "trailer_accel": "TrlAcc", "station": "Dist",
}
SPEEDS_KMH = (60.0, 80.0, 100.0)


@pytest.fixture(scope="module")
def raws():
    return simulate_braking([(20000.0, v) for v in SPEEDS_KMH], interval_s=INTERVAL_S)


def logger_groups(raw, decimate: int = DECIMATE) -> list[MdfGroup]:
    """``raw`` as a logger would record it: CAN group first, then the analogue group."""
    col = {n: raw.data[:, j] for j, n in enumerate(raw.names)}
    fast = MdfGroup(raw.time_s, ("KingpinFx", "KingpinFz", "BrakeP"), ("kN", "kN", "bar"),
                    np.column_stack([col["Fx_H"] / 1e3, col["Fz_H"] / 1e3, col["Pbk_Con"] * 10]),
                    comment="analogue 100 Hz")
    s = slice(None, None, decimate)
    slow = MdfGroup(raw.time_s[s], ("VehSpd", "AccX", "TrlSpd", "TrlAcc", "Dist"),
                    ("km/h", "m/s^2", "m/s", "g", "m"),
                    np.column_stack([col["Vx"][s], col["Ax"][s] * G0, col["Vx_2"][s] / 3.6,
                                     col["Ax_2"][s], col["Station"][s]]),
                    comment="CAN")
    return [slow, fast]


def write_logger_file(raw, path: Path, decimate: int = DECIMATE) -> Path:
    write_mdf_groups(logger_groups(raw, decimate), path, title=raw.title)
    return path


def without_master(data: bytes, sync_type: int | None = None) -> bytes:
    """The MDF4 ``data`` with every master channel made a plain channel (or of ``sync_type``).

    asammdf always writes a time master; a logger that does not is imitated by editing the
    channel blocks: ``##CN``, reserved, length, link count, links, then cn_type (2 = master) and
    cn_sync_type (1 = time).
    """
    out = bytearray(data)
    at = out.find(b"##CN")
    while at >= 0:
        (n_links,) = struct.unpack_from("<Q", out, at + 16)
        body = at + 24 + 8 * n_links
        if out[body] == 2:
            if sync_type is None:
                out[body:body + 2] = b"\x00\x00"
            else:
                out[body + 1] = sync_type
        at = out.find(b"##CN", at + 4)
    return bytes(out)


# -- one group: the run as it was ---------------------------------------------------------------


def test_one_group_round_trip_keeps_names_units_title(raws, tmp_path):
    raw = raws[1]
    path = write_run(raw, tmp_path / "BR20080.mf4", "mdf4")[0]
    back = read_raw(path)
    assert back.format == "mdf4"
    assert back.names == raw.names and back.units == raw.units
    assert back.title == raw.title
    np.testing.assert_array_equal(back.data, raw.data)
    np.testing.assert_array_equal(back.time_s, raw.time_s)
    assert back.notes == () and back.retime is None
    run = read_run(path)
    assert (run.name, run.payload_kg, run.speed_kmh) == ("BR20080", 20000.0, 80.0)
    assert run.metadata["warnings"] == []
    csv = read_run(write_run(raw, tmp_path / "BR20080.csv", "csv-native")[0])
    for role in ("speed", "accel", "hitch_fx", "hitch_fz", "brake", "trailer_speed"):
        np.testing.assert_allclose(run.signal(role), csv.signal(role), rtol=1e-12, atol=1e-9)


def test_content_decides_and_directories_list_mdf(raws, tmp_path):
    data = write_logger_file(raws[0], tmp_path / "log.mf4").read_bytes()
    assert detect_format({"log.mf4": data}) == "mdf4"
    assert detect_format({"renamed.dat": data}) == "mdf4"
    write_mdf_groups(logger_groups(raws[0]), tmp_path / "old.mdf", version="3.30")
    assert detect_format({"old.mdf": (tmp_path / "old.mdf").read_bytes()}) == "mdf3"
    run3 = read_run(tmp_path / "old.mdf", channel_map=LOGGER_MAP)
    run4 = read_run(tmp_path / "log.mf4", channel_map=LOGGER_MAP)
    assert run3.format == "mdf3" and run3.name == "old"
    np.testing.assert_allclose(run3.hitch_fx_N, run4.hitch_fx_N)
    listed = [p.name for p, _ in expand_inputs([tmp_path])]
    assert listed == ["log.mf4", "old.mdf"]


# -- two rates, the logger's names and units ------------------------------------------------------


def test_two_rates_resampled_onto_the_hitch_channel_and_said_so(raws, tmp_path):
    raw = raws[2]
    path = write_logger_file(raw, tmp_path / "BR20100.mf4")
    run = read_run(path, channel_map=LOGGER_MAP)
    csv = read_run(write_run(raw, tmp_path / "BR20100.csv", "csv-native")[0])
    # the analogue group is the time base: its channels are the file's, converted only
    np.testing.assert_array_equal(run.time_s, raw.time_s)
    np.testing.assert_allclose(run.hitch_fx_N, csv.hitch_fx_N, rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(run.hitch_fz_N, csv.hitch_fz_N, rtol=1e-12, atol=1e-6)
    np.testing.assert_allclose(run.brake_MPa, csv.brake_MPa, rtol=1e-12, atol=1e-12)
    # the CAN channels are the 25 Hz samples, linearly interpolated (km/h, m/s, m/s^2 and g to SI)
    s = slice(None, None, DECIMATE)
    for role in ("speed", "trailer_speed", "accel", "trailer_accel"):
        expected = np.interp(csv.time_s, csv.time_s[s], csv.signal(role)[s])
        np.testing.assert_allclose(run.signal(role), expected, rtol=1e-12, atol=1e-9)
    assert not np.allclose(run.accel_mps2, csv.accel_mps2, atol=0.1)  # the resampling shows
    (note,) = run.metadata["warnings"]
    assert "VehSpd, AccX, TrlSpd, TrlAcc, Dist" in note and "25 Hz" in note and "100 Hz" in note
    assert "linear interpolation" in note and "'KingpinFx'" in note
    assert run.channels["hitch_fx"] == "KingpinFx" and run.channels["speed"] == "VehSpd"
    assert (run.payload_kg, run.speed_kmh) == (20000.0, 100.0)  # from the title in the header


def test_the_time_base_follows_the_channel_map(raws, tmp_path):
    path = write_logger_file(raws[0], tmp_path / "log.mf4")
    # no channel map: no Fx_H in the file, so the fastest group is the time base
    raw = read_raw(path)
    assert raw.time_s.shape == raws[0].time_s.shape and "fastest group" in raw.notes[0]
    # the hitch force named in the slow group: everything goes onto its 25 Hz base
    can, fast = logger_groups(raws[0])
    can = MdfGroup(can.time_s, (*can.names, "FxCan"), (*can.units, "kN"),
                   np.column_stack([can.data, fast.data[::DECIMATE, 0]]), comment="CAN")
    write_mdf_groups([can, fast], tmp_path / "can.mf4")
    slow = read_run(tmp_path / "can.mf4", channel_map={**LOGGER_MAP, "hitch_fx": "FxCan"})
    assert slow.n_samples == len(raws[0].time_s[::DECIMATE])
    assert slow.dt_s == pytest.approx(DECIMATE * INTERVAL_S)
    assert "KingpinFx, KingpinFz, BrakeP" in slow.metadata["warnings"][0]
    assert "time base of 'FxCan'" in slow.metadata["warnings"][0]
    # build_run on a raw read without a map still finds the hitch channel's base
    again = build_run(raw, channel_map=LOGGER_MAP)
    np.testing.assert_array_equal(again.hitch_fx_N, read_run(path, channel_map=LOGGER_MAP).hitch_fx_N)


def test_groups_covering_different_spans_keep_the_overlap(raws, tmp_path):
    raw = raws[0]
    slow, fast = logger_groups(raw)
    late = MdfGroup(slow.time_s[5:], slow.names, slow.units, slow.data[5:], comment="CAN")
    write_mdf_groups([late, fast], tmp_path / "late.mf4", title=raw.title)
    run = read_run(tmp_path / "late.mf4", channel_map=LOGGER_MAP)
    assert run.time_s[0] == pytest.approx(late.time_s[0])
    assert any("were dropped: not every channel group covers them" in w
               for w in run.metadata["warnings"])
    apart = MdfGroup(slow.time_s + 100.0, slow.names, slow.units, slow.data, comment="CAN")
    write_mdf_groups([apart, fast], tmp_path / "apart.mf4")
    with pytest.raises(RunFormatError, match="share no time span"):
        read_run(tmp_path / "apart.mf4", channel_map=LOGGER_MAP)


def test_a_jittering_logger_clock_is_regridded(raws, tmp_path):
    raw = raws[0]
    slow, fast = logger_groups(raw)
    rng = np.random.default_rng(3)
    jitter = fast.time_s + rng.uniform(-0.1, 0.1, fast.time_s.shape) * INTERVAL_S
    jitter[0], jitter[-1] = fast.time_s[0], fast.time_s[-1]
    shaky = MdfGroup(jitter, fast.names, fast.units, fast.data, comment="analogue")
    write_mdf_groups([slow, shaky], tmp_path / "jitter.mf4", title=raw.title)
    run = read_run(tmp_path / "jitter.mf4", channel_map=LOGGER_MAP)
    assert run.dt_s == pytest.approx(INTERVAL_S, rel=1e-6)
    assert any("jitters" in w and "uniform grid" in w for w in run.metadata["warnings"])


# -- refused files ---------------------------------------------------------------------------------


def test_a_role_channel_missing_names_the_closest(raws, tmp_path):
    path = write_logger_file(raws[0], tmp_path / "log.mf4")
    with pytest.raises(RunFormatError, match=r"'Kingpin_Fx' named for hitch_fx is not in the file; "
                                             r"closest channels in the file: KingpinFx"):
        read_run(path, channel_map={**LOGGER_MAP, "hitch_fx": "Kingpin_Fx"})
    run = read_run(path, channel_map={k: v for k, v in LOGGER_MAP.items() if k != "speed"})
    with pytest.raises(RunFormatError, match=r"missing required channel 'Vx' for speed.*channel_map"):
        run.require("speed")


def test_kingpin_in_an_unknown_unit_is_refused(raws, tmp_path):
    slow, fast = logger_groups(raws[0])
    odd = MdfGroup(fast.time_s, fast.names, ("daN", "kN", "bar"), fast.data)
    write_mdf_groups([slow, odd], tmp_path / "odd.mf4")
    with pytest.raises(RunFormatError, match=r"channel 'KingpinFx'.*unknown force unit 'daN'"):
        read_run(tmp_path / "odd.mf4", channel_map=LOGGER_MAP)


@pytest.mark.parametrize("fraction", [0.02, 0.5, 0.97, 0.999])
def test_a_truncated_file_is_refused_with_where_it_ends(raws, tmp_path, fraction):
    data = write_logger_file(raws[0], tmp_path / "log.mf4").read_bytes()
    cut = data[: int(len(data) * fraction)]
    with pytest.raises(RunFormatError, match=r"truncated MDF file: .* the file ends at byte "
                                             rf"{len(cut)}") as err:
        read_run_files({"log.mf4": cut}, channel_map=LOGGER_MAP)
    assert err.value.source == "log.mf4"


@pytest.mark.parametrize("cycles", [10**6, 2**40, 2**63])
def test_a_damaged_cycle_count_is_refused_before_anything_is_allocated(raws, tmp_path, cycles):
    # Found by bench/fuzz_readers.py: a 1 kB file whose group claimed 1.3e9 records made the
    # reader allocate 9.5 GiB. A group cannot hold more records than the data blocks' bytes.
    data = bytearray(write_logger_file(raws[0], tmp_path / "log.mf4").read_bytes())
    at = data.index(b"##CG")
    n_links = struct.unpack_from("<Q", data, at + 16)[0]
    struct.pack_into("<Q", data, at + 24 + 8 * n_links + 8, cycles)  # after record_id
    with pytest.raises(RunFormatError, match=rf"channel group 0 'CAN': the group claims {cycles} "
                                             r"records of \d+ bytes .* but the file's data "
                                             r"blocks hold \d+ bytes: its cycle count is damaged"):
        read_run_files({"log.mf4": bytes(data)}, channel_map=LOGGER_MAP)


@pytest.mark.parametrize("version", ["4.10", "3.30"])
def test_a_list_of_blocks_that_loops_back_is_refused_not_followed_for_ever(raws, tmp_path,
                                                                          version):
    # Found by bench/fuzz_readers.py: asammdf follows the data-group list to its end.
    path = tmp_path / ("log.mf4" if version.startswith("4") else "log.mdf")
    write_mdf_groups(logger_groups(raws[0]), path, version=version)
    data = bytearray(path.read_bytes())
    if version.startswith("4"):
        first = struct.unpack_from("<Q", data, 88)[0]
        struct.pack_into("<Q", data, first + 24, first)
    else:
        first = struct.unpack_from("<I", data, 68)[0]
        struct.pack_into("<I", data, first + 4, first)
    with pytest.raises(RunFormatError, match=rf"the list of data groups loops back to the block "
                                             rf"at byte {first}"):
        read_run_files({"log.mf4": bytes(data)}, channel_map=LOGGER_MAP)


def test_a_channel_group_without_time_is_refused(raws, tmp_path):
    data = write_logger_file(raws[0], tmp_path / "log.mf4").read_bytes()
    with pytest.raises(RunFormatError, match=r"channel group 0 'CAN': no time channel \(no master "
                                             r"channel\) in this group: its channels time, VehSpd"):
        read_run_files({"log.mf4": without_master(data)})
    with pytest.raises(RunFormatError, match=r"channel group 0 'CAN': the group's master channel "
                                             r"'time' is distance, not time"):
        read_run_files({"log.mf4": without_master(data, sync_type=3)})


def test_two_channels_of_one_name_are_refused(raws, tmp_path):
    slow, fast = logger_groups(raws[0])
    clash = MdfGroup(slow.time_s, ("VehSpd", "AccX", "TrlSpd", "TrlAcc", "KingpinFx"), slow.units,
                     slow.data, comment="CAN")
    write_mdf_groups([clash, fast], tmp_path / "clash.mf4")
    with pytest.raises(RunFormatError, match=r"two channels named 'KingpinFx' \(channel group 0 "
                                             r"'CAN' and channel group 1"):
        read_raw(tmp_path / "clash.mf4")


def test_a_file_without_numeric_channels_is_refused(tmp_path):
    empty = MdfGroup(np.arange(5.0), (), (), np.zeros((5, 0)))
    write_mdf_groups([empty], tmp_path / "empty.mf4")
    with pytest.raises(RunFormatError, match="no numeric channels"):
        read_raw(tmp_path / "empty.mf4")


# -- a fit of MDF runs is the fit of the same runs as CSV -----------------------------------------


def _fit(runs):
    (case,) = fit_runs(runs, FitOptions(compare=(), cross_validate=False, seed=7)).load_cases
    return case


def test_fit_of_mdf_runs_equals_fit_of_csv_runs(raws, tmp_path):
    csv = [read_run(write_run(r, tmp_path / r.source, "csv-native")[0]) for r in raws]
    same_rate = [read_run(write_logger_file(r, tmp_path / f"{r.source[:-4]}-1.mf4", decimate=1),
                          channel_map=LOGGER_MAP, name=r.source[:-4]) for r in raws]
    can_rate = [read_run(write_logger_file(r, tmp_path / f"{r.source[:-4]}.mf4"),
                         channel_map=LOGGER_MAP) for r in raws]
    reference, exact, resampled = _fit(csv), _fit(same_rate), _fit(can_rate)
    # two groups at one rate: nothing is interpolated, only names and units differ
    for name, value in reference.parameters.items():
        assert exact.parameters[name] == pytest.approx(value, rel=1e-8)
    # speed and acceleration at 25 Hz instead of 100 Hz: measured up to 0.14 standard errors
    # (0.7 % in the cost); the tolerance is 0.25 standard errors and 1.5 %
    for name, value in reference.parameters.items():
        assert abs(resampled.parameters[name] - value) < 0.25 * reference.std_errors[name], name
    assert resampled.cost_rms_N == pytest.approx(reference.cost_rms_N, rel=0.015)
    assert resampled.parameters != reference.parameters  # the resampling does show


def test_write_mdf_renames_for_a_logger(raws, tmp_path):
    path = write_mdf(raws[0], tmp_path / "r.mf4", rename={"Fx_H": "KingpinFx"})[0]
    raw = read_raw(path)
    assert "KingpinFx" in raw.names and "Fx_H" not in raw.names


def test_a_group_whose_time_steps_back_is_refused_naming_it(raws, tmp_path):
    slow, fast = logger_groups(raws[0])
    t = slow.time_s.copy()
    t[7] = t[6]  # a logger that stamped two frames alike
    write_mdf_groups([MdfGroup(t, slow.names, slow.units, slow.data, comment="CAN"), fast],
                     tmp_path / "stuck.mf4")
    with pytest.raises(RunFormatError, match=r"channel group 0 'CAN', sample 7: time of channel "
                                             r"group 0 'CAN' does not increase \(0\.24 then 0\.24 s\)"):
        read_run(tmp_path / "stuck.mf4", channel_map=LOGGER_MAP)


def test_a_run_from_a_logger_file_pickles_with_its_groups(raws, tmp_path):
    import pickle

    run = read_run(write_logger_file(raws[0], tmp_path / "log.mf4"), channel_map=LOGGER_MAP)
    again = pickle.loads(pickle.dumps(run))
    np.testing.assert_array_equal(again.speed_mps, run.speed_mps)
    assert again.raw.retime is not None and again.metadata["warnings"] == run.metadata["warnings"]
