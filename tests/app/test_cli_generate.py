"""``hitchfit generate``: the real console script, its files read back by the project's readers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model.formats import expand_inputs, read_run
from model.reference import generate_dataset
from model.run import parse_thesis_name

HITCHFIT = Path(sys.executable).parent / "hitchfit"
NINE = sorted(f"BR{p:02d}{s:03d}" for p in (10, 20, 30) for s in (60, 80, 100))
FILES = {"csv": (".csv",), "erd": (".erd", ".bin"), "vs": (".vs", ".vsb")}
FORMAT = {"csv": "csv-native", "erd": "erd", "vs": "vs32"}


def hitchfit(*args: str, **kwargs) -> subprocess.CompletedProcess:
    if not HITCHFIT.exists():
        pytest.fail(f"console script {HITCHFIT} is not installed (pip install -e .)")
    return subprocess.run([str(HITCHFIT), *args], capture_output=True, text=True, timeout=120, **kwargs)


@pytest.mark.parametrize("fmt", ["csv", "erd", "vs"])
def test_generate_writes_the_nine_runs_readable_with_load_case_from_the_names(tmp_path, fmt):
    out = tmp_path / "runs"
    proc = hitchfit("generate", str(out), "--format", fmt)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""  # no progress bar when stderr is not a terminal
    expected = {f"{n}{ext}" for n in NINE for ext in FILES[fmt]} | {"manifest.json"}
    assert {p.name for p in out.iterdir()} == expected

    manifest = json.loads((out / "manifest.json").read_text())
    assert [e["name"] for e in manifest["runs"]] == NINE
    for entry in manifest["runs"]:
        assert entry["format"] == FORMAT[fmt]
        assert entry["files"] == [f"{entry['name']}{ext}" for ext in FILES[fmt]]
        assert (entry["payload_kg"], entry["speed_kmh"]) == parse_thesis_name(entry["name"])

    primaries = sorted(out.glob(f"BR*{FILES[fmt][0]}"))
    assert [p.stem for p in primaries] == NINE
    for path in primaries:
        run = read_run(path)  # no manifest help: the name alone says the load case
        payload, speed = parse_thesis_name(path.name)
        assert run.format == FORMAT[fmt]
        assert (run.payload_kg, run.speed_kmh) == (payload, speed)
        assert run.metadata["payload_source"] == "name"
        assert run.n_samples == 481 and run.dt_s == pytest.approx(0.025, rel=1e-6)
        assert run.speed_mps[0] * 3.6 == pytest.approx(speed, abs=0.01)
        assert run.hitch_fx_N.min() < -50e3 and run.brake_MPa.max() > 0.5


def test_generate_options_reach_the_files_and_match_the_library(tmp_path):
    args = ["--interval", "0.05", "--payloads", "20000,30000", "--speeds", "80", "--grade", "2",
            "--noise", "0.01", "--seed", "3"]
    proc = hitchfit("generate", str(tmp_path / "cli"), *args)
    assert proc.returncode == 0, proc.stderr
    manifest = json.loads((tmp_path / "cli" / "manifest.json").read_text())
    gen = manifest["generator"]
    assert (gen["interval_s"], gen["grade_deg"], gen["noise"], gen["seed"]) == (0.05, 2.0, 0.01, 3)
    assert [e["name"] for e in manifest["runs"]] == ["BR20080", "BR30080"]

    generate_dataset(tmp_path / "lib", fmt="csv", payloads_kg=[20000, 30000], speeds_kmh=[80],
                     interval_s=0.05, grade_deg=2.0, noise=0.01, seed=3)
    for name in ("BR20080.csv", "BR30080.csv", "manifest.json"):
        assert (tmp_path / "cli" / name).read_bytes() == (tmp_path / "lib" / name).read_bytes()

    for path, kwargs in expand_inputs([tmp_path / "cli"]):
        run = read_run(path, **kwargs)
        assert run.n_samples == 241
        np.testing.assert_allclose(np.diff(run.time_s), 0.05, rtol=1e-9)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--payloads", "15500"], "BRmmsss"),
        (["--payloads", "ten"], "comma-separated numbers"),
        (["--interval", "-1"], "positive"),
        (["--noise", "-0.1"], ">= 0"),
        (["--noise", "inf"], "finite"),
        (["--speeds", "60,nan"], "finite"),
        (["--format", "xls"], "invalid choice"),
    ],
)
def test_generate_refuses_bad_arguments_cleanly(tmp_path, args, message):
    proc = hitchfit("generate", str(tmp_path / "out"), *args)
    assert proc.returncode == 2
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out" / "manifest.json").exists()


def test_generate_draws_a_progress_bar_on_a_terminal(tmp_path):
    master, slave = os.openpty()
    try:
        proc = subprocess.Popen([str(HITCHFIT), "generate", str(tmp_path / "tty"), "--payloads", "10000",
                                 "--speeds", "60"], stdout=slave, stderr=slave)
    finally:
        os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # EIO once the child has closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    assert proc.wait(timeout=120) == 0
    text = b"".join(chunks).decode("utf-8", "replace")
    assert "simulating" in text and "%|" in text
    assert "wrote 1 runs" in text
