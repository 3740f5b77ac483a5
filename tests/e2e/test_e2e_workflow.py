"""The whole workflow against a real ``hitchfit serve``: upload the nine reference runs in every
format, fit, poll, fetch the report and a plot, and get exactly what ``hitchfit fit`` gets."""

from __future__ import annotations

import json
import subprocess

import pytest
from live_server import hitchfit_exe
from service_helpers import wait_for_fit

from model.formats import read_run, write_run

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

SUFFIX = {"csv-native": ".csv", "csv-converted": ".csv", "erd": ".erd", "vs32": ".vs",
          "vs64": ".vs", "mat": ".mat"}
FORMAT_OF = {"BR10060": "csv-native", "BR10080": "csv-converted", "BR10100": "mat",
             "BR20060": "erd", "BR20080": "erd", "BR20100": "erd",
             "BR30060": "vs32", "BR30080": "vs64", "BR30100": "vs32"}
PSO = {"particles": 20, "iterations": 60, "restarts": 2, "seed": 7}


@pytest.fixture(scope="module")
def runs_in_every_format(reference_dir, tmp_path_factory):
    """The nine reference runs rewritten, each in the format of :data:`FORMAT_OF`."""
    out = tmp_path_factory.mktemp("every-format")
    files: dict[str, list] = {}
    for name, fmt in FORMAT_OF.items():
        run = read_run(reference_dir / f"{name}.csv")
        files[name] = write_run(run.raw, out / f"{name}{SUFFIX[fmt]}", fmt)
    return out, files


def test_upload_fit_report_plot_and_match_the_cli(start_server, runs_in_every_format, tmp_path):
    directory, files = runs_in_every_format
    server = start_server(HITCHFIT_WORKERS="2")
    with server.client() as http:
        ids = []
        for name, paths in files.items():
            parts = [("files", (p.name, p.read_bytes(), "application/octet-stream")) for p in paths]
            r = http.post("/runs", files=parts)
            assert r.status_code == 201, r.text
            body = r.json()
            assert body["format"] == FORMAT_OF[name]
            assert body["name"] == name and body["payload_kg"] == int(name[2:4]) * 1000
            ids.append(body["id"])
        assert len(http.get("/runs").json()) == 9

        r = http.post("/fits", json={"run_ids": ids, "pso": PSO})
        assert r.status_code == 202 and r.headers["location"].startswith("/fits/")
        fit = wait_for_fit(http, r.json()["id"], timeout_s=300)
        assert fit["status"] == "succeeded", fit["error"]
        served = http.get(f"/fits/{fit['id']}/report").json()
        md = http.get(f"/fits/{fit['id']}/report", params={"format": "md"})
        assert md.status_code == 200 and "BR20080" in md.text
        html = http.get(f"/fits/{fit['id']}/report", params={"format": "html"})
        assert html.status_code == 200 and "<html" in html.text.lower()
        plot = next(u for u in fit["links"]["plots"] if u.endswith("fit_BR20080.png"))
        png = http.get(plot)
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG")

    out = tmp_path / "cli"
    cli = subprocess.run(
        [hitchfit_exe(), "fit", str(directory), "--out", str(out), "--quiet",
         "--particles", str(PSO["particles"]), "--iterations", str(PSO["iterations"]),
         "--restarts", str(PSO["restarts"]), "--seed", str(PSO["seed"])],
        cwd=tmp_path, capture_output=True, text=True, timeout=600, check=False)
    assert cli.returncode == 0, cli.stderr
    local = json.loads((out / "report.json").read_text())

    assert [lc["payload_kg"] for lc in served["load_cases"]] == [10000, 20000, 30000]
    for ours, theirs in zip(served["load_cases"], local["load_cases"], strict=True):
        assert ours["runs"] == theirs["runs"]
        assert ours["cost_rms_N"] == pytest.approx(theirs["cost_rms_N"], rel=1e-9)
        assert ours["pso"]["best_costs"] == pytest.approx(theirs["pso"]["best_costs"], rel=1e-9)
        for p, value in theirs["parameters"].items():
            assert ours["parameters"][p] == pytest.approx(value, rel=1e-6, abs=1e-9)
    assert served["input_sha256"] == local["input_sha256"]
    assert not (tmp_path / "report.log").exists() and not (server.workdir / "report.log").exists()
