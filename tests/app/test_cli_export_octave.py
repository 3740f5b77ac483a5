"""The exported MATLAB function run in GNU Octave reproduces ``hitchfit predict``, for every model
of the catalogue, on a reference run; and ``hitchfit predict`` / ``hitchfit export`` as a user
runs them.

Without ``octave`` on PATH the Octave tests skip, unless ``HITCHFIT_REQUIRE_OCTAVE=1`` (CI), where
they fail.
"""

from __future__ import annotations

import csv
import json
import shutil
import subprocess

import numpy as np
import pytest
from service_helpers import hitchfit_exe, require_tool

from app.cli.fit import load_runs
from model.hitch import MODELS, get_model

FAST = ["--particles", "12", "--iterations", "15", "--restarts", "1", "--seed", "1",
        "--compare", "none", "--no-cross-validation", "--no-plots", "--quiet"]

TOLERANCE = {"static": 1e-9, "dynamic": 1e-6}
"""Largest ``max|F_octave - F_predict| / max|F_predict|``: the static models differ only by the
order of a dot product's rounding, a lag by its recursion against hitchfit's FFT convolution."""

CASES = [(name, {}) for name in sorted(MODELS)] + [("lagged", {"base": "two-mode"})]


def _octave() -> str:
    return require_tool(("octave-cli", "octave"), "GNU Octave (Debian package octave) is not "
                        "installed", "HITCHFIT_REQUIRE_OCTAVE")


def _hitchfit(*args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([hitchfit_exe(), *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=600)


def _in_octave(octave: str, fname: str, run_file, m2_kg: float, cwd) -> np.ndarray:
    """The exported function ``fname`` (an .m file in ``cwd``) on ``run_file``'s SI inputs at
    semitrailer mass ``m2_kg``, run in Octave."""
    (run,) = load_runs([run_file])
    inputs = np.column_stack([run.speed_mps, run.accel_mps2, run.displacement_m, run.hitch_fz_N,
                              run.brake_MPa])
    np.savetxt(cwd / "inputs.csv", inputs, delimiter=",", fmt="%.17g")
    script = (f"d = dlmread('inputs.csv', ','); "
              f"F = {fname}(d(:,1), d(:,2), d(:,3), d(:,4), d(:,5), {m2_kg:.17g}); "
              "fid = fopen('out.txt', 'w'); fprintf(fid, '%.17g\\n', F); fclose(fid);")
    o = subprocess.run([octave, "--no-gui", "--norc", "--quiet", "--eval", script],
                       cwd=cwd, capture_output=True, text=True, timeout=300)
    assert o.returncode == 0, o.stderr
    return np.loadtxt(cwd / "out.txt")


@pytest.fixture(scope="module")
def reports(reference_dir, tmp_path_factory):
    """(model, options) index -> report.json of a quick fit of two reference runs (10 t and 20 t
    at 80 km/h: two load cases; the polish of a lagged two-mode model on all nine takes minutes)."""
    _octave()  # skip (or fail) before fitting anything
    runs = tmp_path_factory.mktemp("two-runs")
    for name in ("BR10080.csv", "BR20080.csv"):
        shutil.copy(reference_dir / name, runs / name)
    out = {}
    for i, (name, options) in enumerate(CASES):
        d = tmp_path_factory.mktemp(f"fit-{name}")
        extra = [a for k, v in options.items() for a in ("--model-option", f"{k}={v}")]
        r = _hitchfit("fit", runs, "--out", d, "--model", name, *extra, *FAST)
        assert r.returncode == 0, r.stderr
        out[i] = d / "report.json"
    return out


@pytest.mark.slow
@pytest.mark.parametrize("case", range(len(CASES)),
                         ids=[f"{n}-{'-'.join(o.values())}" if o else n for n, o in CASES])
def test_the_exported_matlab_function_reproduces_hitchfit_predict_in_octave(
        case, reports, reference_dir, tmp_path):
    octave = _octave()
    name, options = CASES[case]
    report = reports[case]
    run_file = reference_dir / "BR20080.csv"
    r = _hitchfit("predict", report, run_file, "--out", tmp_path / "pred")
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "pred" / "BR20080.csv", newline="") as fh:
        predicted = np.array([float(row["predicted_N"]) for row in csv.DictReader(fh)])
    r = _hitchfit("export", report, "--format", "matlab", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    fname = "hitchfit_" + name.replace("-", "_")
    assert (tmp_path / f"{fname}.m").is_file()

    got = _in_octave(octave, fname, run_file, 28730, tmp_path)
    assert got.shape == predicted.shape
    rel = float(np.max(np.abs(got - predicted)) / np.max(np.abs(predicted)))
    kind = "dynamic" if get_model(name, **options).n_dynamic else "static"
    print(f"\noctave vs hitchfit predict, {name} {options or ''}: largest relative difference "
          f"{rel:.3g}")
    assert rel <= TOLERANCE[kind]
    # m2 chose the 20 t load case (28 730 kg): another load case's coefficients differ clearly
    other = _in_octave(octave, fname, run_file, 18730, tmp_path)
    assert np.max(np.abs(other - predicted)) > 1e-3 * np.max(
        np.abs(predicted))


@pytest.mark.slow
def test_predict_and_export_on_the_command_line(reference_dir, tmp_path):
    report = tmp_path / "fit" / "report.json"
    r = _hitchfit("fit", reference_dir, "--out", report.parent, *FAST)
    assert r.returncode == 0, r.stderr
    r = _hitchfit("predict", report, reference_dir, "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    fitted = json.loads(report.read_text())
    per_run = {p["name"]: p for lc in fitted["load_cases"] for p in lc["per_run"]}
    assert len(doc["predictions"]) == 9
    for p in doc["predictions"]:
        assert p["fitted"] and p["metrics"] == per_run[p["name"]]
    r = _hitchfit("predict", report, reference_dir / "BR10060.csv")
    assert r.returncode == 0 and "BR10060" in r.stdout and "NRMSE" in r.stdout

    r = _hitchfit("predict", report, tmp_path / "missing.csv")
    assert r.returncode == 2 and "missing.csv" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "bad.json").write_text("{\"model\": ")
    r = _hitchfit("predict", tmp_path / "bad.json", reference_dir / "BR10060.csv")
    assert r.returncode == 2 and "bad.json, line 1: not JSON" in r.stderr
    r = _hitchfit("export", reference_dir / "manifest.json", "--format", "csv", "--out",
                  tmp_path / "x.csv")
    assert r.returncode == 2 and "lacks 'model', 'load_cases'" in r.stderr

    r = _hitchfit("export", report, "--format", "csv", "--out", tmp_path / "model.csv")
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "model.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [float(row["payload_kg"]) for row in rows] == [10000.0, 20000.0, 30000.0]
    r = _hitchfit("export", report, "--format", "json", "--out", tmp_path / "model.json")
    assert r.returncode == 0
    assert json.loads((tmp_path / "model.json").read_text())["model"] == "velocity"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["velocity", "lagged"])
def test_the_model_across_payloads_in_octave_predicts_an_unfitted_payload_as_hitchfit(
        name, reference_dir, tmp_path):
    """Fit 10/20/30 t with one model across payloads, predict a 25 t run nobody fitted, and get
    the same force from the exported function at m2 = 8 730 + 25 000 kg."""
    octave = _octave()
    runs = tmp_path / "runs"
    runs.mkdir()
    for p in ("10080", "20080", "30080"):
        shutil.copy(reference_dir / f"BR{p}.csv", runs / f"BR{p}.csv")
    r = _hitchfit("fit", runs, "--out", tmp_path / "fit", "--model", name,
                  "--payload-model", "linear", *FAST)
    assert r.returncode == 0, r.stderr
    report = tmp_path / "fit" / "report.json"
    assert json.loads(report.read_text())["across_payload"]["payloads_kg"] == [10000, 20000, 30000]
    r = _hitchfit("generate", tmp_path / "new", "--payloads", "25000", "--speeds", "80")
    assert r.returncode == 0, r.stderr
    run_file = tmp_path / "new" / "BR25080.csv"
    r = _hitchfit("predict", report, run_file, "--out", tmp_path / "pred", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["predictions"][0]["predicted_by"] == "across-payload"
    with open(tmp_path / "pred" / "BR25080.csv", newline="") as fh:
        predicted = np.array([float(row["predicted_N"]) for row in csv.DictReader(fh)])

    r = _hitchfit("export", report, "--format", "matlab", "--out", tmp_path)
    assert r.returncode == 0, r.stderr
    fname = "hitchfit_" + name
    text = (tmp_path / f"{fname}.m").read_text()
    assert "p = P0 + Pm2 * m2;" in text
    got = _in_octave(octave, fname, run_file, 8730 + 25000, tmp_path)
    rel = float(np.max(np.abs(got - predicted)) / np.max(np.abs(predicted)))
    print(f"\noctave vs hitchfit predict, {name} across payloads at 25 t: largest relative "
          f"difference {rel:.3g}")
    assert rel <= TOLERANCE["dynamic" if name == "lagged" else "static"]

    r = _hitchfit("export", report, "--format", "csv", "--out", tmp_path / "model.csv")
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "model.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [row["kind"] for row in rows] == ["load-case"] * 3 + ["across-payload"]
    assert rows[-1]["A22_m2"] and not rows[0]["A22_m2"]
