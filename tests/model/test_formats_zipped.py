"""Zips of run files: a TruckSim-like ``Results`` folder, a zip bomb, traversal, a zip of zips."""

from __future__ import annotations

import io
import stat
import zipfile
from pathlib import Path

import numpy as np
import pytest
from zip_helpers import generate_formats, results_zip

from model.errors import RunFormatError
from model.formats import read_run
from model.formats.zipped import (
    UnsafeZipError,
    ZipLimitError,
    ZipLimits,
    is_zip,
    read_zip,
)


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> dict[str, Path]:
    """``hitchfit generate`` output in each format (three speeds of one payload each)."""
    return generate_formats(tmp_path_factory.mktemp("generated"))


def test_a_results_folder_reads_every_run_and_lists_the_rest(generated):
    data, expected = results_zip(generated)
    assert is_zip(data)
    got = read_zip(data, source="Results.zip")
    assert len(got.runs) == 9
    by_member = {next(iter(zr.files)): zr for zr in got.runs}
    assert set(by_member) == set(expected)
    for member, (payload, speed, thesis) in expected.items():
        zr = by_member[member]
        run = zr.run
        assert (run.payload_kg, run.speed_kmh) == (payload, speed)
        if member.endswith(".csv"):  # a CSV has no title: the run is named after its folder
            assert run.name == member.split("/")[1] and run.format == "csv-native"
        else:  # ERD and VS carry the title, which starts with the thesis-style name
            assert run.name.startswith(thesis) and run.name == run.raw.title
        # the same files read from disk give the same channels
        fmt = {"csv": "csv", "erd": "erd", "vs": "vs"}[Path(member).suffix[1:]]
        ref = read_run(generated[fmt] / f"{thesis}{Path(member).suffix}")
        np.testing.assert_array_equal(run.hitch_fx_N, ref.hitch_fx_N)
        assert list(zr.files)[0] == member and len(zr.files) == (1 if fmt == "csv" else 2)
        assert zr.build["payload_kg"] == payload
    reasons = {s["member"]: s["reason"] for s in got.skipped}
    pars = [m for m in reasons if m.endswith(".par")]
    assert len(pars) == 9 and all("not a run" in reasons[m] for m in pars)
    assert "not a run" in reasons["Results/picture.png"]
    assert "binary data" in reasons["Results/picture.png"]
    assert len(got.skipped) == 10


def test_without_a_manifest_the_thesis_name_in_the_title_gives_the_load_case(generated):
    data, expected = results_zip(generated, manifest=False)
    got = read_zip(data)
    for zr in got.runs:
        payload, speed, _ = expected[next(iter(zr.files))]
        if zr.run.format == "csv-native":
            assert zr.run.payload_kg is None  # neither name nor title says it
        else:
            assert (zr.run.payload_kg, zr.run.speed_kmh) == (payload, speed)
    forced = read_zip(data, payload_kg=12345.0)
    assert {zr.run.payload_kg for zr in forced.runs} == {12345.0}


def test_clashing_titles_get_the_folders_short_id(generated):
    vs = generated["vs"]
    buf = io.BytesIO()
    ids = ["3f2a9c1e-0000-4000-8000-000000000001", "77aa01bc-0000-4000-8000-000000000002"]
    with zipfile.ZipFile(buf, "w") as zf:
        for run_id in ids:
            zf.write(vs / "BR30080.vs", f"Results/Run_{run_id}/LastRun.vs")
            zf.write(vs / "BR30080.vsb", f"Results/Run_{run_id}/LastRun.vsb")
    got = read_zip(buf.getvalue())
    names = [zr.run.name for zr in got.runs]
    title = read_run(vs / "BR30080.vs").raw.title
    assert names == [f"{title} 3f2a9c1e", f"{title} 77aa01bc"]
    assert [zr.build["name"] for zr in got.runs] == names


def test_a_header_without_its_data_file_and_the_reverse_are_skipped(generated):
    erd = generated["erd"]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.write(erd / "BR20060.erd", "a/BR20060.erd")
        zf.write(erd / "BR20080.bin", "b/BR20080.bin")
        zf.write(erd / "BR20100.erd", "c/BR20100.erd")
        zf.write(erd / "BR20100.bin", "c/BR20100.bin")
        zf.writestr("c/broken.csv", "Time,Vx\n0,1\n0.1,x\n")
    got = read_zip(buf.getvalue())
    assert [zr.run.name.split()[0] for zr in got.runs] == ["BR20100"]
    reasons = {s["member"]: s["reason"] for s in got.skipped}
    assert "'BR20060.bin' is not in the zip" in reasons["a/BR20060.erd"]
    assert "without its header 'BR20080.erd'" in reasons["b/BR20080.bin"]
    assert reasons["c/broken.csv"] == "line 3, column 2: cell 'x' in column 2 ('Vx') is not a number"


# -- refused as a whole -----------------------------------------------------------------------------


def test_a_zip_bomb_is_refused_naming_the_ratio_limit():
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("Results/Run_1/LastRun.csv", b"0" * (64 << 20))
    data = buf.getvalue()
    assert len(data) < 1 << 20
    with pytest.raises(ZipLimitError, match=r"unpacks to \d+ times its compressed size; at most "
                                            r"100 times .*limit: compression ratio") as err:
        read_zip(data, source="bomb.zip")
    assert err.value.limit == "ratio" and err.value.found > 100 and err.value.source == "bomb.zip"
    with pytest.raises(ZipLimitError, match=r"limit: total uncompressed size") as err:
        read_zip(data, limits=ZipLimits(max_unzipped_bytes=8 << 20, max_ratio=1e9))
    assert err.value.limit == "unzipped_bytes" and err.value.allowed == 8 << 20


def test_the_sizes_are_counted_as_they_come_out_not_as_declared(monkeypatch):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for k in range(3):
            zf.writestr(f"r{k}.csv", b"1" * (3 << 20))
    # a directory that understates the sizes: the check before unpacking passes, the count fails
    from model.formats import zipped

    monkeypatch.setattr(zipped, "_check", lambda zf, limits, source: zf.infolist())
    with pytest.raises(ZipLimitError, match="total uncompressed size"):
        read_zip(buf.getvalue(), limits=ZipLimits(max_unzipped_bytes=5 << 20, max_ratio=1e9))


def test_too_many_members_is_refused():
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for k in range(12):
            zf.writestr(f"f{k}.txt", "x")
    with pytest.raises(ZipLimitError, match=r"12 members; at most 10 .*limit: member count") as err:
        read_zip(buf.getvalue(), limits=ZipLimits(max_members=10))
    assert err.value.limit == "members"


@pytest.mark.parametrize("member, why", [
    ("../outside.csv", "'..' component"),
    ("Results/../../etc/cron.d/x", "'..' component"),
    ("/etc/passwd", "absolute path"),
    ("C:/Windows/x.csv", "absolute path"),
    ("..\\windows.csv", "'..' component"),
])
def test_a_traversal_member_refuses_the_zip(generated, member, why):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.write(generated["csv"] / "BR10060.csv", "Results/Run_1/LastRun.csv")
        zf.writestr(member, "Time,Vx\n0,1\n")
    with pytest.raises(UnsafeZipError, match=why) as err:
        read_zip(buf.getvalue())
    assert "nothing in the zip was read" in str(err.value)


def test_a_link_member_refuses_the_zip():
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        info = zipfile.ZipInfo("Results/Run_1/LastRun.csv")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(info, "/etc/passwd")
    with pytest.raises(UnsafeZipError, match="symbolic link"):
        read_zip(buf.getvalue())


def test_a_zip_of_zips_skips_the_inner_zips(generated):
    inner, _ = results_zip(generated)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("batch1.zip", inner)
        zf.writestr("batch2.dat", inner)  # a zip by content, whatever its name
        zf.write(generated["csv"] / "BR10080.csv", "loose/BR10080.csv")
    got = read_zip(buf.getvalue())
    assert [zr.run.name for zr in got.runs] == ["loose"]
    assert got.runs[0].run.payload_kg == 10000.0  # thesis name of the file, in the build
    reasons = {s["member"]: s["reason"] for s in got.skipped}
    assert set(reasons) == {"batch1.zip", "batch2.dat"}
    assert all("a zip inside the zip is not opened" in r for r in reasons.values())


def test_not_a_zip_is_a_format_error(tmp_path):
    with pytest.raises(RunFormatError, match="not a readable zip file"):
        read_zip(b"Time,Vx\n0,1\n", source="runs.zip")
