"""``hitchfit inspect``, ``fit`` and ``analyze`` take a ``.zip`` of runs wherever they take a
directory; the members a zip skips are warnings, a zip refused as a whole is a one-line error."""

from __future__ import annotations

import json

import pytest
from zip_helpers import generate_formats, results_zip, zip_of

from app.cli import main

FAST = ["--particles", "12", "--iterations", "20", "--restarts", "1", "--no-cross-validation",
        "--compare", "none", "--no-plots", "--quiet"]


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    return generate_formats(tmp_path_factory.mktemp("generated"))


@pytest.fixture
def results(tmp_path, generated):
    data, expected = results_zip(generated)
    path = tmp_path / "Results.zip"
    path.write_bytes(data)
    return path, expected


def test_inspect_reads_every_run_of_a_zip(results, capsys):
    path, expected = results
    assert main(["inspect", "--json", str(path)]) == 0
    out = capsys.readouterr()
    records = json.loads(out.out)
    assert len(records) == 9
    assert sorted((r["payload_kg"], r["speed_kmh"]) for r in records) == \
        sorted((p, s) for p, s, _ in expected.values())
    assert out.err.count("warning:") == 10 and "skipped Results/picture.png" in out.err


def test_fit_and_analyze_take_a_zip_beside_files(results, generated, tmp_path, capsys):
    path, _ = results
    # the zip names its CSV runs after their folders, so the file is a tenth run
    extra = str(generated["csv"] / "BR10060.csv")
    assert main(["fit", str(path), extra, "--out", str(tmp_path / "fit"), *FAST]) == 0
    report = json.loads((tmp_path / "fit" / "report.json").read_text())
    assert [lc["payload_kg"] for lc in report["load_cases"]] == [10000, 20000, 30000]
    assert [len(lc["per_run"]) for lc in report["load_cases"]] == [4, 3, 3]
    assert main(["analyze", str(path), "--out", str(tmp_path / "an"), "--no-plots"]) == 0
    analysis = json.loads((tmp_path / "an" / "analysis.json").read_text())
    assert len(analysis["runs"]) == 9
    capsys.readouterr()


def test_a_refused_zip_is_one_line_and_exit_2(tmp_path, generated, capsys):
    data, _ = results_zip(generated, extra=(("../../escape.csv", b"Time,Vx\n0,1\n"),))
    path = tmp_path / "evil.zip"
    path.write_bytes(data)
    for argv in (["inspect", str(path)], ["fit", str(path), "--out", str(tmp_path / "o")],
                 ["analyze", str(path), "--out", str(tmp_path / "a")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "'../../escape.csv'" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "o").exists()


def test_a_zip_without_runs_is_an_error(tmp_path, capsys):
    path = tmp_path / "empty.zip"
    path.write_bytes(zip_of({"a.par": b"PARSFILE\nEND\n"}))
    assert main(["inspect", str(path)]) == 2
    err = capsys.readouterr().err
    assert "skipped a.par" in err and "no run in this zip" in err
