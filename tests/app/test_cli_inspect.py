"""``hitchfit inspect``, run as the installed console script on real files."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from service_helpers import hitchfit_exe

from model.formats import write_run
from model.run import G0, RawRun

KEYS = ["name", "format", "n_samples", "duration_s", "sample_interval_s", "channels", "payload_kg",
        "speed_kmh", "brake_onset_s", "peak_decel_g", "hitch_fx_min_N", "hitch_fz_static_N"]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([hitchfit_exe(), "inspect", *map(str, args)], capture_output=True, text=True,
                          timeout=120, check=False)


def _braking(n: int = 480) -> RawRun:
    t = np.arange(n) * 0.025
    on = t >= 2.0
    ax = np.where(on, -0.5, 0.0)
    v = 60.0 + (np.cumsum(ax) - ax) * 0.025 * G0 * 3.6
    cols = {"Vx": v, "Ax": ax, "Fx_H": np.where(on, -90e3, 2e3), "Fz_H": np.where(on, 160e3, 147e3),
            "Pbk_Con": np.where(on, 0.8, 0.0), "PbkCh_L1": np.where(on, 0.6, 0.0),
            "Fx_H2": np.where(on, -30e3, 0.0)}
    return RawRun("mem", "memory", tuple(cols), (None,) * len(cols), np.column_stack(list(cols.values())), t)


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("runs")
    write_run(_braking(), d / "BR10060.csv", "csv-native")
    write_run(_braking(), d / "laden.erd", "erd")
    (d / "manifest.json").write_text(json.dumps({"generator": {}, "runs": [
        {"name": "laden", "file": "laden.erd", "files": ["laden.erd", "laden.bin"], "format": "erd",
         "payload_kg": 30000, "speed_kmh": 60}]}))
    return d


def test_json_for_a_directory_and_a_sample(runs_dir, samples_dir):
    sample = samples_dir / "erd-carsim2020" / "Run_138f1911_LastRun.erd"
    proc = _run("--json", runs_dir, sample)
    assert proc.returncode == 0, proc.stderr
    records = json.loads(proc.stdout)
    assert [r["name"] for r in records] == ["BR10060", "laden", "Run_138f1911_LastRun"]
    for rec in records:
        assert list(rec) == KEYS
    csv, erd, carsim = records
    assert csv["format"] == "csv-native" and erd["format"] == "erd"
    assert csv["n_samples"] == 480 and csv["duration_s"] == pytest.approx(479 * 0.025)
    assert csv["sample_interval_s"] == pytest.approx(0.025)
    assert (csv["payload_kg"], csv["speed_kmh"]) == (10000.0, 60.0)  # from the name
    assert (erd["payload_kg"], erd["speed_kmh"]) == (30000.0, 60.0)  # from manifest.json
    assert csv["brake_onset_s"] == pytest.approx(2.0)
    assert csv["peak_decel_g"] == pytest.approx(0.5)
    assert csv["hitch_fx_min_N"] == -90e3
    assert csv["hitch_fz_static_N"] == pytest.approx(147e3)  # the mean before brake onset
    assert {"name": "Vx", "units": "km/h"} in csv["channels"]  # the VehicleSim default it assumed
    assert {"name": "Fx_H2", "units": None} in csv["channels"]
    assert erd["hitch_fx_min_N"] == pytest.approx(-90e3)  # float32 in the .bin
    assert carsim["format"] == "erd" and carsim["n_samples"] == 805 and len(carsim["channels"]) == 990
    assert carsim["speed_kmh"] == pytest.approx(130.0, abs=1e-3)
    assert carsim["hitch_fx_min_N"] is None and carsim["hitch_fz_static_N"] is None
    assert {"name": "Vx", "units": "km/h"} in carsim["channels"]


def test_options_override_name_and_channels(runs_dir):
    proc = _run("--json", "--payload-kg", "12000", "--speed-kmh", "65",
                "--channel", "brake=PbkCh_L1", "--channel", "hitch_fx=Fx_H2", runs_dir / "BR10060.csv")
    assert proc.returncode == 0, proc.stderr
    (rec,) = json.loads(proc.stdout)
    assert (rec["payload_kg"], rec["speed_kmh"]) == (12000.0, 65.0)
    assert rec["hitch_fx_min_N"] == -30e3
    assert "disagrees with the speed channel" in proc.stderr  # 65 given, 60 at brake onset


def test_every_role_can_be_mapped_the_tyre_forces_too(runs_dir):
    # tyre_fx has no single default channel (it sums the tractor's wheels), so it is not in
    # DEFAULT_CHANNELS; it is a role all the same.
    proc = _run("--json", "--channel", "tyre_fx=Fx_H2", runs_dir / "BR10060.csv")
    assert proc.returncode == 0, proc.stderr
    proc = _run("--channel", "tyre_fx=Nope", runs_dir / "BR10060.csv")
    assert proc.returncode != 0 and "unknown channel role" not in proc.stderr
    assert "Nope" in proc.stderr and "Traceback" not in proc.stderr


def test_table_for_humans_on_the_samples(samples_dir):
    proc = _run(samples_dir / "vs-trucksim2020" / "Road_e1aa556b.vs",
                samples_dir / "csv-trucksim-excerpts" / "truck-trailer-2022_first-row.csv")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "Road_e1aa556b" in out and "vs64" in out and "1001" in out and "Station [m]" in out
    assert "truck-trailer-2022_first-row" in out and "csv-converted" in out
    assert "min hitch Fx" in out and "-" in out


@pytest.mark.parametrize(
    ("relative", "expected"),
    [
        ("erd-carsim2020/Run_099bc55d_Run_out_tab.txt", "Run_099bc55d_Run_out_tab.txt: unknown format"),
        ("vs-trucksim2020/Run_9d3edc5f_Run.vs", "missing sibling file 'Run_9d3edc5f_Run.vsb'"),
    ],
)
def test_bad_sample_files_exit_nonzero_with_a_clear_message(samples_dir, relative, expected):
    proc = _run(samples_dir / relative)
    assert proc.returncode != 0
    assert expected in proc.stderr
    assert "Traceback" not in proc.stderr and proc.stderr.startswith("hitchfit: error:")


def test_bad_file_and_unknown_role(tmp_path):
    bad = tmp_path / "ragged.csv"
    bad.write_text("Time,Vx\n0, 1\n0.025, 1, 2\n")
    proc = _run(bad)
    assert proc.returncode != 0 and "ragged.csv: line 3" in proc.stderr
    assert "Traceback" not in proc.stderr
    proc = _run("--channel", "brakes=Pbk_Con", bad)
    # the same argument check as fit's and predict's: before any file is read
    assert proc.returncode == 2 and "argument --channel: unknown channel role 'brakes'" in proc.stderr
    assert "roles: " in proc.stderr
    assert "Traceback" not in proc.stderr


def test_non_finite_numbers_are_argument_errors(runs_dir):
    proc = _run("--json", "--payload-kg", "nan", runs_dir / "BR10060.csv")
    assert proc.returncode == 2
    assert "argument --payload-kg: expected a finite number" in proc.stderr
    assert "Traceback" not in proc.stderr
