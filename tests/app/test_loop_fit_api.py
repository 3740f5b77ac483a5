"""The closed loop through the front ends: ``hitchfit fit --objective output-error`` on runs
``hitchfit generate`` wrote, ``hitchfit predict`` on them, and the REST fit and prediction
requests (a bad objective is a 422 problem naming the field)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from service_helpers import upload, wait_for_fit

HITCHFIT = Path(sys.executable).with_name("hitchfit")
QUICK_ARGS = ["--particles", "10", "--iterations", "12", "--restarts", "1", "--seed", "2",
              "--no-cross-validation", "--quiet"]


def _hitchfit(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(HITCHFIT), *map(str, args)], capture_output=True, text=True,
                          timeout=600)


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("generated")
    proc = _hitchfit("generate", out, "--interval", "0.05", "--payloads", "10000",
                     "--speeds", "60,100")
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.slow
def test_cli_output_error_fit_end_to_end(generated, tmp_path):
    out = tmp_path / "fit"
    proc = _hitchfit("fit", generated, "--out", out, "--objective", "output-error",
                     "--output-error-speed-weight", "2000", *QUICK_ARGS)
    assert proc.returncode == 0, proc.stderr
    assert "closed loop 10 t: stable 2/2 runs" in proc.stdout
    assert "output-error cost" in proc.stdout
    report = json.loads((out / "report.json").read_text())
    assert report["settings"]["objective"] == "output-error"
    lc = report["load_cases"][0]
    oe = lc["output_error"]
    assert oe["available"] and oe["speed_weight_N_per_mps"] == 2000.0
    assert oe["cost_output_error"] <= oe["cost_equation_error"]
    assert oe["iterations"] >= 1 and oe["evaluations"] > oe["iterations"]
    assert all(p["closed_loop"]["stable"] for p in lc["per_run"])
    assert "closed_loop" in report["timings"] and "output_error" in report["timings"]
    assert (out / "plots" / "closed_loop_10000kg.png").stat().st_size > 0
    assert "Output-error fit" in (out / "report.md").read_text()
    assert "Closed loop" in (out / "report.html").read_text()

    proc = _hitchfit("predict", out / "report.json", generated, "--json")
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    by_name = {p["name"]: p for p in lc["per_run"]}
    for p in doc["predictions"]:
        assert p["closed_loop"] == by_name[p["name"]]["closed_loop"]
    proc = _hitchfit("predict", out / "report.json", generated)
    assert proc.returncode == 0, proc.stderr
    assert "loop NRMSE %" in proc.stdout
    row = next(line for line in proc.stdout.splitlines() if line.startswith("BR10060"))
    assert f"{by_name['BR10060']['closed_loop']['fx_nrmse_pct']:.3f}" in row


def test_cli_refuses_a_bad_objective_and_speed_weight(generated, tmp_path):
    proc = _hitchfit("fit", generated, "--out", tmp_path / "x", "--objective", "closed")
    assert proc.returncode == 2 and "invalid choice: 'closed'" in proc.stderr
    proc = _hitchfit("fit", generated, "--out", tmp_path / "x", "--objective", "output-error",
                     "--output-error-speed-weight", "-1", *QUICK_ARGS)
    assert proc.returncode == 2
    assert "output_error_speed_weight must be a finite number from 0" in proc.stderr
    assert "Traceback" not in proc.stderr


def _upload_generated(client, generated: Path) -> list[str]:
    ids = []
    for path in sorted(generated.glob("BR*.csv")):
        r = upload(client, [(path.name, path.read_bytes())])
        assert r.status_code in (200, 201), r.text
        ids.append(r.json()["id"])
    return ids


def test_rest_bad_objective_is_a_422_naming_the_field(client, generated):
    ids = _upload_generated(client, generated)
    r = client.post("/fits", json={"run_ids": ids, "objective": "closed-loop"})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert "objective" in body["detail"]
    assert "'equation-error' or 'output-error'" in body["detail"]
    r = client.post("/fits", json={"run_ids": ids, "output_error_speed_weight": -2})
    assert r.status_code == 422 and "output_error_speed_weight" in r.json()["detail"]
    assert client.get("/fits").json() == []


@pytest.mark.slow
def test_rest_output_error_fit_and_predictions_with_closed_loop(client, generated):
    ids = _upload_generated(client, generated)
    r = client.post("/fits", json={
        "run_ids": ids, "objective": "output-error", "compare": ["legacy"],
        "cross_validate": False, "pso": {"particles": 8, "iterations": 8, "restarts": 1}})
    assert r.status_code == 202, r.text
    fit = wait_for_fit(client, r.json()["id"])
    assert fit["status"] == "succeeded", fit["error"]
    lc = fit["report"]["load_cases"][0]
    assert lc["output_error"]["cost_output_error"] <= lc["output_error"]["cost_equation_error"]
    assert set(fit["report"]["comparison"][0]["closed_loop"]) == {"velocity", "legacy"}
    assert any(p.endswith("closed_loop_10000kg.png") for p in fit["links"]["plots"])
    png = client.get(next(p for p in fit["links"]["plots"] if "closed_loop" in p))
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    r = client.post(f"/fits/{fit['id']}/predictions", json={"run_ids": ids})
    assert r.status_code == 200, r.text
    per_run = {p["name"]: p for p in lc["per_run"]}
    for p in r.json()["predictions"]:
        assert p["closed_loop"]["stable"]
        assert p["closed_loop"] == per_run[p["name"]]["closed_loop"]
        assert p["metrics"] == per_run[p["name"]]
