"""``hitchfit analyze``: the console script on real files in TruckSim formats."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model.formats import write_run
from model.run import run_from_arrays
from model.units import G0
from model.vehicle import DEFAULT_TRAILER_TARE_KG, VehicleParams

HITCHFIT = Path(sys.executable).with_name("hitchfit")
V = VehicleParams()
FX_PER_KMH = 400.0
EXT = {"csv-native": ".csv", "erd": ".erd", "vs64": ".vs", "mat": ".mat"}


def write_stop(directory: Path, name: str, payload_kg: float, speed_kmh: float, fmt: str,
               *, drop=()) -> Path:
    """A stop at 0.5 g whose peak |F_xh| is 0.2 m2 a + FX_PER_KMH x speed, with Fz_H and Fz_A3
    from the load-transfer equations."""
    dt = 0.05
    t = np.arange(0.0, 10.0 + dt / 2, dt)
    ramp = np.clip((t - 1.0) / 0.5, 0.0, 1.0)
    v = np.maximum(speed_kmh / 3.6 - 0.5 * G0 * np.clip(t - 1.25, 0, None), 0.0)
    decel = 0.5 * ramp * (v > 0)
    m2 = DEFAULT_TRAILER_TARE_KG + payload_kg
    w = m2 * G0 / V.trailer_wheelbase_m
    dw = -m2 * (V.H2_m - V.H1_m) * V.K2 / V.trailer_wheelbase_m * decel * G0
    ch = {"Vx": v * 3.6, "Ax": -decel, "Ax_2": -decel, "Pbk_Con": 8.0 * ramp * (v > 0),
          "Fx_H": -(0.2 * m2 * decel * G0 + FX_PER_KMH * speed_kmh * ramp * (v > 0)),
          "Fz_H": w * V.B2_m - dw, "Fz_A3": w * V.C2_m + dw}
    for k in drop:
        ch.pop(k)
    run = run_from_arrays(name, t, ch)
    return write_run(run, directory / f"{name}{EXT[fmt]}", fmt)[0]


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("runs")
    fmts = ["csv-native", "erd", "vs64", "mat"]
    for i, (payload, speed) in enumerate([(10, 60), (30, 60), (30, 80), (30, 100)]):
        write_stop(d, f"BR{payload:02d}{speed:03d}", payload * 1000, speed, fmts[i % len(fmts)])
    return d


def inprocess(capsys, *args):
    from app.cli import main

    capsys.readouterr()
    try:
        rc = main([str(a) for a in args])
    except SystemExit as exc:
        rc = exc.code
    out, err = capsys.readouterr()
    return rc, out, err


def test_analyze_writes_json_markdown_and_plots(runs_dir, tmp_path):
    out = tmp_path / "analysis"
    proc = subprocess.run([str(HITCHFIT), "analyze", str(runs_dir), "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    d = json.loads((out / "analysis.json").read_text())
    assert [r["name"] for r in d["runs"]] == ["BR10060", "BR30060", "BR30080", "BR30100"]
    assert all(r["axle_load_channel"] == "Fz_A3" and r["accel_source"] == "Ax_2" for r in d["runs"])
    trend = next(t for t in d["trends"]
                 if t["payload_kg"] == 30000 and t["quantity"] == "peak_abs_hitch_fx_N")
    assert trend["slope_per_kmh"] == pytest.approx(FX_PER_KMH, rel=1e-4)
    assert trend["r2"] == pytest.approx(1.0, abs=1e-6)
    assert "less than in proportion" in trend["verdict"]
    for r in d["runs"]:
        m2 = DEFAULT_TRAILER_TARE_KG + r["payload_kg"]
        assert r["peak_abs_load_transfer_N"] == pytest.approx(
            m2 * (V.H2_m - V.H1_m) * V.K2 / V.trailer_wheelbase_m * 0.5 * G0, rel=1e-4)
        assert r["implied_K2"] == pytest.approx(V.K2, rel=1e-3)
    md = (out / "analysis.md").read_text()
    assert md.startswith("# Load-transfer analysis") and "| BR30080 |" in md
    for name in ("peaks_vs_speed", "load_transfer_BR10060", "load_transfer_BR30100"):
        assert (out / "plots" / f"{name}.png").is_file()
        assert (out / "plots" / f"{name}.svg").is_file()
    assert "BR30100" in proc.stdout and "30 t: peak |F_xh| grows linearly" in proc.stdout
    assert "wrote analysis.json, analysis.md and 5 plots" in proc.stdout


def test_tare_grade_and_no_plots(runs_dir, tmp_path, capsys):
    rc, out, err = inprocess(capsys, "analyze", runs_dir / "BR30060.erd", runs_dir / "BR30100.mat",
                             "--out", tmp_path, "--tare-kg", "7000", "--grade-deg", "2",
                             "--no-plots")
    assert rc == 0, err
    d = json.loads((tmp_path / "analysis.json").read_text())
    assert d["tare_kg"] == 7000 and d["grade_deg"] == 2
    assert [r["semitrailer_mass_kg"] for r in d["runs"]] == [37000, 37000]
    assert not (tmp_path / "plots").exists()
    assert "30 t: peak |F_xh|" in out and "not tested" in out  # two speeds only


def test_runs_without_payload_are_analysed_with_a_note(tmp_path, capsys):
    write_stop(tmp_path, "stop_a", 20000, 70, "csv-native")
    rc, out, err = inprocess(capsys, "analyze", tmp_path / "stop_a.csv", "--out", tmp_path / "o",
                             "--no-plots")
    assert rc == 0, err
    d = json.loads((tmp_path / "o" / "analysis.json").read_text())
    assert d["runs"][0]["payload_kg"] is None
    assert any("no payload" in w for w in d["runs"][0]["warnings"])


def test_missing_measurements_fall_back_to_the_equations(tmp_path, capsys):
    write_stop(tmp_path, "BR20080", 20000, 80, "erd", drop=("Ax_2", "Fz_A3", "Fz_H"))
    rc, out, err = inprocess(capsys, "analyze", tmp_path / "BR20080.erd", "--out", tmp_path / "o",
                             "--no-plots")
    assert rc == 0, err
    (r,) = json.loads((tmp_path / "o" / "analysis.json").read_text())["runs"]
    assert r["accel_source"] == "tractor (Ax)"
    assert r["hitch_fz_measured_N"] is None and r["axle_load_measured_N"] is None
    assert r["hitch_fz_model_N"]["max"] > r["static_hitch_fz_N"]


def test_bad_input_exits_2_without_traceback(tmp_path, capsys):
    bad = tmp_path / "BR10060.erd"
    bad.write_text("ERDFILEV2.00\nthis is not a header\n")
    for args in (["analyze", bad, "--out", tmp_path / "o"],
                 ["analyze", tmp_path / "nope", "--out", tmp_path / "o"],
                 ["analyze", tmp_path, "--out", tmp_path / "o", "--grade-deg", "steep"]):
        rc, out, err = inprocess(capsys, *args)
        assert rc == 2 and "Traceback" not in err and "error:" in err, args
    assert not (tmp_path / "o").exists()


def test_an_output_that_cannot_be_written_exits_2(runs_dir, tmp_path, capsys):
    blocker = tmp_path / "taken"
    blocker.write_text("a file where the output directory should go")
    rc, out, err = inprocess(capsys, "analyze", runs_dir / "BR30060.erd", "--out", blocker,
                             "--no-plots")
    assert rc == 2 and "Traceback" not in err
    assert err.startswith("hitchfit analyze: error: cannot write") and "taken" in err
