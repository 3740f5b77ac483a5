"""``hitchfit fit`` as a user runs it: the console script on real files in TruckSim formats."""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model.formats import write_run
from model.hitch import get_model
from model.run import run_from_arrays

HITCHFIT = Path(sys.executable).with_name("hitchfit")
THETA = np.array([180.0, 2.2e4, 2.5, 0.08, 2.5e3, 400.0])  # A21 A22 A23 B24 C25 O_ff
FAST = ["--particles", "16", "--iterations", "40", "--restarts", "1", "--seed", "3"]
EXT = {"csv-native": ".csv", "csv-converted": ".csv", "erd": ".erd", "vs32": ".vs", "vs64": ".vs",
       "mat": ".mat"}


def braking_channels(payload_kg, speed_kmh, seed, dt=0.05):
    """Channels of a stop whose Fx_H is the velocity model (plus noise): the inputs vary
    independently enough for every coefficient to be identifiable."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 9.0 + dt / 2, dt)
    ramp = np.clip((t - 1.0) / 0.6, 0.0, 1.0)
    v = np.maximum(speed_kmh / 3.6 - 4.5 * np.clip(t - 1.2, 0, None), 0.0)
    moving = v > 0
    ax_g = -0.46 * ramp * moving + 0.02 * np.sin(2.7 * t)
    ch = {"Vx": v * 3.6, "Ax": ax_g,
          "Fz_H": payload_kg * 5.0 + 9e4 - 1.5e4 * ax_g + 900 * np.cos(1.3 * t),
          "Pbk_Con": 7.5 * ramp * moving * (1 + 0.1 * np.sin(0.9 * t)), "Fx_H": np.zeros_like(t)}
    probe = run_from_arrays("probe", t, ch)
    scale = np.array([1.0, payload_kg / 2e4, 1.0, 1.0, 1.0, 1.0])
    ch["Fx_H"] = (get_model("velocity").predict((THETA * scale)[None], probe)[0]
                  + 500.0 * rng.standard_normal(t.size))
    return t, ch


def write_runs(directory: Path, cases, *, rename=None, names=None) -> list[Path]:
    """Write ``cases`` (payload_kg, speed_kmh, fmt) as files; returns the primary files."""
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for i, (payload, speed, fmt) in enumerate(cases):
        t, ch = braking_channels(payload, speed, seed=i)
        for old, new in (rename or {}).items():
            ch[new] = ch.pop(old)
        name = names[i] if names else f"BR{payload // 1000:02d}{speed:03d}"
        run = run_from_arrays(name, t, ch)
        out.append(write_run(run, directory / f"{name}{EXT[fmt]}", fmt)[0])
    return out


def hitchfit(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([str(HITCHFIT), *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=300)


class Result:
    def __init__(self, returncode, stdout, stderr):
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def hitchfit_inprocess(capsys, *args) -> Result:
    """The same entry point in this process: for argument and input errors, which fail before
    any fit (a subprocess each would only add interpreter start-ups)."""
    from app.cli import main

    capsys.readouterr()
    try:
        rc = main([str(a) for a in args])
    except SystemExit as exc:  # argparse
        rc = exc.code
    out, err = capsys.readouterr()
    return Result(rc, out, err)


def assert_clean_error(proc, *fragments):
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith("hitchfit fit: error:") or "error:" in proc.stderr
    for f in fragments:
        assert f in proc.stderr, proc.stderr


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("runs")
    write_runs(d, [(20000, 60, "csv-native"), (20000, 80, "erd"), (20000, 100, "vs32")])
    return d


@pytest.fixture(scope="module")
def fitted(runs_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("out") / "report"
    return hitchfit("fit", runs_dir, "--out", out, *FAST), out


@pytest.mark.slow  # a full fit with every plot: seconds of matplotlib
def test_fit_writes_the_report_and_prints_the_table(fitted):
    proc, out = fitted
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert "RMS model (N)" in lines[1] and "NRMSE (%)" in lines[1]
    for name in ("BR20060", "BR20080", "BR20100"):
        assert any(f"({name})" in line for line in lines)
    d = json.loads((out / "report.json").read_text())
    (lc,) = d["load_cases"]
    assert lc["payload_kg"] == 20000.0 and sorted(lc["runs"]) == ["BR20060", "BR20080", "BR20100"]
    assert d["settings"]["particles"] == 16 and d["settings"]["seed"] == 3
    assert {i["format"] for i in d["inputs"]} == {"csv-native", "erd", "vs32"}
    assert [c["model"] for c in d["comparison"]] == ["velocity"]
    assert "legacy" in d["comparison"][0]["cost_rms_N"]
    # The fit is good on clean synthetic data: within a few % of the noise floor.
    assert all(p["nrmse_pct"] < 10 for p in lc["per_run"])
    rows = list(csv.DictReader(io.StringIO((out / "runs.csv").read_text())))
    assert sorted(r["run"] for r in rows) == sorted(lc["runs"])
    md = (out / "report.md").read_text()
    assert "## Load-transfer analysis" in md and "| BR20080 |" in md
    assert (out / "report.html").read_text().startswith("<!DOCTYPE html>")
    # PNGs by default, no SVGs (--plots png,svg asks for both)
    for plot in ("fit_BR20060", "fit_BR20100", "convergence_20000kg", "coefficients",
                 "peaks_vs_speed", "load_transfer_BR20080"):
        assert (out / "plots" / f"{plot}.png").read_bytes().startswith(b"\x89PNG")
    assert not list((out / "plots").glob("*.svg"))
    assert not (out / "plot-data.npz").exists()
    n_plots = len(list((out / "plots").iterdir()))
    assert f"wrote report.json, report.md, report.html, runs.csv and {n_plots} plots" in proc.stdout
    assert 'src="plots/fit_BR20080.png"' in (out / "report.html").read_text()


@pytest.mark.parametrize("flags, formats", [(["--plots", "png,svg"], {".png", ".svg"}),
                                            (["--plots", "svg"], {".svg"})])
def test_plots_in_the_formats_asked_for(runs_dir, tmp_path, flags, formats):
    out = tmp_path / "out"
    proc = hitchfit("fit", runs_dir / "BR20060.csv", runs_dir / "BR20080.erd", "--out", out,
                    *flags, "--no-cross-validation", "--compare", "none", *FAST)
    assert proc.returncode == 0, proc.stderr
    files = list((out / "plots").iterdir())
    names = {p.stem for p in files}
    assert {p.suffix for p in files} == formats
    # every plot in every format asked for: fit per run, convergence, coefficients, analysis
    assert names == {"fit_BR20060", "fit_BR20080", "convergence_20000kg", "coefficients",
                     "peaks_vs_speed", "load_transfer_BR20060", "load_transfer_BR20080"}
    assert len(files) == len(names) * len(formats)
    assert f"and {len(names)} plots to" in proc.stdout
    link = ".png" if ".png" in formats else ".svg"
    assert f'src="plots/fit_BR20080{link}"' in (out / "report.html").read_text()


@pytest.mark.parametrize("flags, words", [
    (["--plots", "bmp"], ["argument --plots", "png, svg or png,svg", "bmp"]),
    (["--plots", ""], ["argument --plots"]),
    (["--no-plots", "--plots", "png"], ["--no-plots and --plots"]),
    (["--embed-plots", "--plots", "svg"], ["--embed-plots", "add png to --plots"]),
])
def test_contradictory_or_unknown_plot_flags_exit_2(runs_dir, tmp_path, capsys, flags, words):
    proc = hitchfit_inprocess(capsys, "fit", runs_dir, "--out", tmp_path / "out", *flags, *FAST)
    assert_clean_error(proc, *words)
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_no_progress_bar_when_not_on_a_terminal(fitted):
    proc, _ = fitted
    assert "%|" not in proc.stderr and "it/s" not in proc.stderr


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs a pseudo-terminal")
def test_progress_bar_on_a_terminal(runs_dir, tmp_path):
    master, slave = os.openpty()
    proc = subprocess.Popen([str(HITCHFIT), "fit", str(runs_dir / "BR20060.csv"),
                             str(runs_dir / "BR20080.erd"), "--out", str(tmp_path), "--no-plots",
                             "--no-cross-validation", "--compare", "none", *FAST],
                            stdout=subprocess.PIPE, stderr=slave)
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not chunk:
            break
        seen += chunk
    os.close(master)
    proc.communicate(timeout=300)
    assert proc.returncode == 0
    assert b"%|" in seen and b"fit velocity 20 t" in seen


def test_manifest_gives_payload_and_speed(tmp_path):
    d = tmp_path / "runs"
    files = write_runs(d, [(10000, 60, "csv-converted"), (10000, 90, "mat")],
                       names=["stop_a", "stop_b"])
    manifest = {"generator": {}, "runs": [
        {"name": "stop_a", "file": files[0].name, "files": [files[0].name], "format": "csv-converted",
         "payload_kg": 12500, "speed_kmh": 60},
        {"name": "stop_b", "file": files[1].name, "files": [files[1].name], "format": "mat",
         "payload_kg": 12500, "speed_kmh": 90}]}
    (d / "manifest.json").write_text(json.dumps(manifest))
    proc = hitchfit("fit", d, "--out", tmp_path / "out", "--no-plots", "--no-cross-validation",
                    "--compare", "none", *FAST)
    assert proc.returncode == 0, proc.stderr
    d = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [lc["payload_kg"] for lc in d["load_cases"]] == [12500.0]
    assert {p["name"]: p["speed_kmh"] for p in d["load_cases"][0]["per_run"]} == {"stop_a": 60.0,
                                                                               "stop_b": 90.0}
    assert d["comparison"] == [] or all(set(c["cost_rms_N"]) == {"velocity"} for c in d["comparison"])
    assert "12.5 t, 60 km/h (stop_a)" in proc.stdout


def test_run_without_payload_is_a_clear_error_and_payload_kg_fixes_it(tmp_path, capsys):
    files = write_runs(tmp_path / "runs", [(10000, 60, "csv-native"), (10000, 80, "csv-native")],
                       names=["stop_a", "stop_b"])
    proc = hitchfit_inprocess(capsys, "fit", *files, "--out", tmp_path / "out", *FAST)
    assert_clean_error(proc, "no payload for stop_a, stop_b", "--payload-kg", "manifest.json")
    assert not (tmp_path / "out" / "report.json").exists()
    proc = hitchfit("fit", *files, "--out", tmp_path / "out", "--payload-kg", "15000", "--no-plots",
                    "--no-cross-validation", *FAST)
    assert proc.returncode == 0, proc.stderr
    d = json.loads((tmp_path / "out" / "report.json").read_text())
    assert d["load_cases"][0]["payload_kg"] == 15000.0


def test_unknown_model_lists_the_catalogue(runs_dir, tmp_path, capsys):
    proc = hitchfit("fit", runs_dir, "--out", tmp_path, "--model", "quadratic")
    assert_clean_error(proc, "unknown hitch model 'quadratic'", "velocity", "legacy")
    proc = hitchfit_inprocess(capsys, "fit", runs_dir, "--out", tmp_path, "--compare", "nope")
    assert_clean_error(proc, "unknown hitch model 'nope'")
    proc = hitchfit_inprocess(capsys, "fit", runs_dir, "--out", tmp_path,
                              "--model-option", "fz_source=guess")
    assert_clean_error(proc, "fz_source")
    assert not any(tmp_path.iterdir())


def test_unreadable_and_missing_files(tmp_path, capsys):
    bad = tmp_path / "BR20080.csv"
    bad.write_bytes(b"\x00\x01garbage that is no run\n")
    proc = hitchfit("fit", bad, "--out", tmp_path / "out")
    assert_clean_error(proc, "BR20080.csv")
    proc = hitchfit_inprocess(capsys, "fit", tmp_path / "missing.erd", "--out", tmp_path / "out")
    assert_clean_error(proc, "missing.erd", "no such file")
    empty = tmp_path / "empty"
    empty.mkdir()
    proc = hitchfit_inprocess(capsys, "fit", empty, "--out", tmp_path / "out")
    assert_clean_error(proc, "no run files")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("args", [["--window", "9:1"], ["--window", "abc"], ["--particles", "0"],
                                  ["--channel", "nonsense"], ["--bound", "A21=5:1"],
                                  ["--fix", "A23"]])
def test_bad_arguments_exit_2(runs_dir, tmp_path, capsys, args):
    proc = hitchfit_inprocess(capsys, "fit", runs_dir, "--out", tmp_path, *args)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert f"argument {args[0]}" in proc.stderr


def test_channel_map_renames_the_hitch_force(tmp_path, capsys):
    d = tmp_path / "runs"
    write_runs(d, [(20000, 60, "csv-native"), (20000, 100, "erd")], rename={"Fx_H": "Fx_H2"})
    proc = hitchfit_inprocess(capsys, "fit", d, "--out", tmp_path / "out", *FAST)
    assert_clean_error(proc, "Fx_H")
    proc = hitchfit("fit", d, "--out", tmp_path / "out", "--channel", "hitch_fx=Fx_H2",
                    "--window", "0:6", "--no-plots", "--no-cross-validation", *FAST)
    assert proc.returncode == 0, proc.stderr
    d = json.loads((tmp_path / "out" / "report.json").read_text())
    assert d["settings"]["window_s"] == [0.0, 6.0]
    lc = d["load_cases"][0]
    # Samples within 6 s of brake onset only (onset near 1 s, 0.05 s steps, two runs).
    assert 200 <= lc["n_samples"] <= 2 * 122


def test_bad_parameter_name_is_a_clear_error(runs_dir, tmp_path, capsys):
    proc = hitchfit_inprocess(capsys, "fit", runs_dir, "--out", tmp_path, "--fix", "Z99=0", *FAST)
    assert_clean_error(proc, "Z99")


@pytest.mark.slow  # nine runs, default swarm, 23 plots
def test_fit_on_the_reference_dataset(reference_dir, tmp_path):
    out = tmp_path / "ref"
    proc = hitchfit("fit", reference_dir, "--out", out, "--window", "0:9")
    assert proc.returncode == 0, proc.stderr
    names = [f"BR{p}{s:03d}" for p in (10, 20, 30) for s in (60, 80, 100)]
    for name in names:
        assert any(f"({name})" in line for line in proc.stdout.splitlines()), name
    d = json.loads((out / "report.json").read_text())
    assert [lc["payload_kg"] for lc in d["load_cases"]] == [10000.0, 20000.0, 30000.0]
    for lc in d["load_cases"]:
        assert lc["oracle_gap_pct"] is not None and abs(lc["oracle_gap_pct"]) < 0.1
        assert len(lc["cross_validation"]) == 3
    # Table 3's measure (RMS of F_xh over 9 s after onset) rises with speed in every load case.
    trends = [t for t in d["load_transfer"]["trends"] if t["quantity"] == "rms_hitch_fx_N"]
    assert len(trends) == 3 and all(t["slope_per_kmh"] > 0 for t in trends)
    pngs = sorted(p.stem for p in (out / "plots").glob("*.png"))
    # fits, convergences, closed loops, coefficients, peaks vs speed, load transfers
    assert len(pngs) == 9 + 3 + 3 + 1 + 1 + 9
    assert [p for p in pngs if p.startswith("closed_loop_")] == [
        "closed_loop_10000kg", "closed_loop_20000kg", "closed_loop_30000kg"]
    assert all(p["closed_loop"]["stable"] for lc in d["load_cases"] for p in lc["per_run"])
