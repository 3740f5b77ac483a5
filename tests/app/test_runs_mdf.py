"""MDF4 logger files through the service (upload, fit) and the command line (inspect, fit)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from service_helpers import hitchfit_exe, upload, wait_for_fit

from model.formats.mdf import MdfGroup, write_mdf_groups
from model.reference import simulate_braking
from model.units import G0

CHANNEL_MAP = {"hitch_fx": "KingpinFx", "hitch_fz": "KingpinFz", "brake": "BrakeP",
               "speed": "VehSpd", "accel": "AccX"}
QUICK = {"pso": {"particles": 12, "iterations": 30, "restarts": 1, "seed": 3},
         "cross_validate": False, "compare": []}


@pytest.fixture(scope="module")
def logger_dir(tmp_path_factory) -> Path:
    """Three stops at 20 t as a logger records them: load cells at 50 Hz, CAN at 12.5 Hz."""
    out = tmp_path_factory.mktemp("logger")
    for raw in simulate_braking([(20000.0, v) for v in (60.0, 80.0, 100.0)], interval_s=0.02):
        col = {n: raw.data[:, j] for j, n in enumerate(raw.names)}
        fast = MdfGroup(raw.time_s, ("KingpinFx", "KingpinFz", "BrakeP"), ("kN", "kN", "bar"),
                        np.column_stack([col["Fx_H"] / 1e3, col["Fz_H"] / 1e3, col["Pbk_Con"] * 10]),
                        comment="analogue")
        can = MdfGroup(raw.time_s[::4], ("VehSpd", "AccX"), ("km/h", "m/s^2"),
                       np.column_stack([col["Vx"][::4], col["Ax"][::4] * G0]), comment="CAN")
        write_mdf_groups([can, fast], out / f"{raw.source[:-4]}.mf4", title=raw.title)
    return out


def test_upload_mdf4_then_fit(client, logger_dir):
    ids = []
    for path in sorted(logger_dir.glob("*.mf4")):
        r = upload(client, [(path.name, path.read_bytes())], channel_map=json.dumps(CHANNEL_MAP))
        assert r.status_code == 201, r.text
        body = r.json()
        assert body["format"] == "mdf4" and body["name"] == path.stem
        assert body["payload_kg"] == 20000
        assert body["channel_map"]["hitch_fx"] == "KingpinFx"
        assert body["sample_interval_s"] == pytest.approx(0.02)
        assert any("VehSpd, AccX" in w and "linear interpolation" in w for w in body["warnings"])
        assert body["hitch_fx_min_N"] < -1e4  # kN read as kN, not as N
        ids.append(body["id"])
    r = client.post("/fits", json={"run_ids": ids, **QUICK})
    assert r.status_code == 202, r.text
    fit = wait_for_fit(client, r.json()["id"])
    assert fit["status"] == "succeeded", fit


def test_upload_truncated_mdf4_is_a_422_naming_the_file(client, logger_dir):
    data = (logger_dir / "BR20080.mf4").read_bytes()
    r = upload(client, [("BR20080.mf4", data[: len(data) // 2])])
    assert r.status_code == 422
    assert r.headers["content-type"] == "application/problem+json"
    detail = r.json()["detail"]
    assert "BR20080.mf4" in detail and "truncated MDF file" in detail
    assert client.get("/runs").json() == []


def test_cli_inspect_and_fit_read_mdf4_from_a_directory(logger_dir, tmp_path):
    channels = [arg for role, name in CHANNEL_MAP.items() for arg in ("--channel", f"{role}={name}")]
    proc = subprocess.run([hitchfit_exe(), "inspect", "--json", *channels, str(logger_dir)],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    records = json.loads(proc.stdout)
    assert [r["format"] for r in records] == ["mdf4"] * 3
    assert [r["name"] for r in records] == ["BR20060", "BR20080", "BR20100"]
    proc = subprocess.run([hitchfit_exe(), "fit", str(logger_dir), "--out", str(tmp_path / "out"),
                           *channels, "--particles", "12", "--iterations", "30", "--restarts", "1",
                           "--no-cross-validation", "--no-plots"],
                          capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    (case,) = report["load_cases"]
    assert case["runs"] == ["BR20060", "BR20080", "BR20100"]
