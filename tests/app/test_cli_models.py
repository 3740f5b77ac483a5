"""``hitchfit models``: the catalogue as text and JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from model.hitch import MODELS, get_model

HITCHFIT = Path(sys.executable).with_name("hitchfit")


def hitchfit(*args) -> subprocess.CompletedProcess:
    return subprocess.run([str(HITCHFIT), *args], capture_output=True, text=True, timeout=120)


def test_json_lists_every_model_with_its_parameters():
    proc = hitchfit("models", "--json")
    assert proc.returncode == 0, proc.stderr
    models = json.loads(proc.stdout)
    assert [m["name"] for m in models][0] == "velocity"
    assert sorted(m["name"] for m in models) == sorted(MODELS)
    assert [m["name"] for m in models if m["default"]] == ["velocity"]
    for m in models:
        model = get_model(m["name"])
        assert [p["name"] for p in m["parameters"]] == list(model.param_names)
        assert [p["unit"] for p in m["parameters"]] == list(model.param_units)
        assert m["linear"] == model.is_linear
        assert all(p["description"] for p in m["parameters"])
        assert "fz_source" in m["options"]
        assert [p["name"] for p in m["with_load_transfer"]["extra_parameters"]] == ["K2"]
        assert m["with_load_transfer"]["linear"] is False
    lagged = next(m for m in models if m["name"] == "lagged")
    assert {p["name"]: p["linear"] for p in lagged["parameters"]}["tau"] is False
    assert lagged["options"]["base"] == "velocity"


def test_text_names_parameters_units_and_kind():
    proc = hitchfit("models")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("velocity (default): ") and "[linear in its coefficients]" in lines[0]
    a21 = next(line for line in lines if line.strip().startswith("A21 "))
    assert "N s/m" in a21 and "linear" in a21
    for name in MODELS:
        assert any(line.startswith(f"{name}") for line in lines), name
    assert any("nonlinear" in line and "tau" in line for line in lines)
    assert "with fz_source=load-transfer" in proc.stdout
