"""The README's walk-through, pasted as a new user would, against ``hitchfit serve`` started with
no configuration at all (its data lands in ./hitchfit-data)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from live_server import Server, hitchfit_exe, server_env

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

README = Path(__file__).resolve().parents[2] / "README.md"


def walkthrough_blocks() -> list[tuple[str, str]]:
    text = README.read_text()
    start = text.index("## Walk-through")
    end = text.index("\n## ", start + 10)
    return re.findall(r"```(sh|python)\n(.*?)```", text[start:end], flags=re.S)


def test_the_walkthrough_works_from_an_unconfigured_server(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    env = server_env(tmp_path / "unused")
    del env["HITCHFIT_DATA_DIR"]
    del env["HITCHFIT_WORKERS"]
    server = Server(data_dir=work / "hitchfit-data", workdir=work, env=env)
    server.start()
    try:
        shell_env = {**os.environ, "PATH": f"{Path(hitchfit_exe()).parent}:{os.environ['PATH']}",
                     "HITCHFIT_URL": server.url}
        blocks = walkthrough_blocks()
        assert [kind for kind, _ in blocks] == ["sh", "sh", "sh", "python"]
        for kind, code in blocks:
            if kind == "sh":
                code = code.replace("http://127.0.0.1:8000", server.url)
                argv = ["bash", "-euo", "pipefail", "-c", code]
            else:
                argv = [sys.executable, "-c", code]
            done = subprocess.run(argv, cwd=work, env=shell_env, capture_output=True, text=True,
                                  timeout=600, check=False)
            assert done.returncode == 0, f"{code}\n--- stdout\n{done.stdout}\n--- stderr\n{done.stderr}"
        assert (work / "hitchfit-data" / "hitchfit.db").is_file()
        assert (work / "fit_BR20080.png").read_bytes().startswith(b"\x89PNG")
        assert "BR20080" in (work / "report.md").read_text()
        assert not (work / "report.log").exists()
    finally:
        server.stop()


def test_the_fitted_model_section_predicts_25_t_and_octave_agrees(tmp_path):
    """The README's "Use the fitted model" commands as pasted, then its check.m in Octave."""
    from service_helpers import require_tool

    text = README.read_text()
    start = text.index("## Use the fitted model")
    section = text[start:text.index("\n## ", start + 10)]
    (sh,) = re.findall(r"```sh\n(.*?)```", section, flags=re.S)
    (matlab,) = re.findall(r"```matlab\n(.*?)```", section, flags=re.S)
    octave = require_tool(("octave-cli", "octave"), "GNU Octave (Debian package octave) is not "
                          "installed", "HITCHFIT_REQUIRE_OCTAVE")
    env = {**os.environ, "PATH": f"{Path(hitchfit_exe()).parent}:{os.environ['PATH']}"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", sh], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900, check=False)
    assert done.returncode == 0, f"{sh}\n--- stdout\n{done.stdout}\n--- stderr\n{done.stderr}"
    assert "across" in done.stdout + done.stderr  # predict says the lines predicted it
    (tmp_path / "check.m").write_text(matlab)
    done = subprocess.run([octave, "--no-gui", "--norc", "--quiet", "check.m"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr
    difference = float(re.findall(r"ans\s*=\s*(\S+)", done.stdout)[-1])
    peak = max(abs(float(line.split(",")[2]))
               for line in (tmp_path / "pred" / "BR25080.csv").read_text().splitlines()[1:])
    assert difference <= 1e-9 * peak, (difference, peak)


def test_the_loop_section_fits_output_error_never_worse_in_the_loop(tmp_path):
    """The README's "fitted model in the loop" commands as pasted."""
    import json

    text = README.read_text()
    start = text.index("## The fitted model in the loop")
    section = text[start:text.index("\n## ", start + 10)]
    (sh,) = re.findall(r"```sh\n(.*?)```", section, flags=re.S)
    env = {**os.environ, "PATH": f"{Path(hitchfit_exe()).parent}:{os.environ['PATH']}"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", sh], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=900, check=False)
    assert done.returncode == 0, f"{sh}\n--- stdout\n{done.stdout}\n--- stderr\n{done.stderr}"
    report = json.loads((tmp_path / "fit-oe" / "report.json").read_text())
    assert report["settings"]["objective"] == "output-error"
    for lc in report["load_cases"]:
        oe = lc["output_error"]
        assert oe["cost_output_error"] <= oe["cost_equation_error"]
        assert lc["closed_loop"]["available"] and lc["closed_loop"]["summary"]["stable"] == 3
        assert all(p["closed_loop"]["stable"] for p in lc["per_run"])
    assert (tmp_path / "fit-oe" / "plots" / "closed_loop_20000kg.png").is_file()
