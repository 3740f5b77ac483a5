"""``hitchfit fit DIR --out OUT --dask-scheduler ADDRESS``: a batch fit whose load cases run on a
real two-worker Dask cluster on 127.0.0.1, against the same fit in one process."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
from service_helpers import hitchfit_exe, require_distributed, write_synthetic

distributed = require_distributed()

pytestmark = pytest.mark.slow

ARGS = ["--model", "velocity", "--compare", "legacy", "--particles", "20", "--iterations", "40",
        "--restarts", "2", "--seed", "11", "--no-plots", "--quiet"]


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, host="127.0.0.1",
                      preload=["app.executors.dask"]) as c:
        yield c


@pytest.fixture
def inputs(tmp_path: Path) -> Path:
    d = tmp_path / "runs"
    for p in (10, 20, 30):
        for v in (60, 80):
            write_synthetic(d, f"BR{p:02d}{v:03d}", p * 1000, v, seed=p + v)
    return d


def _fit(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([hitchfit_exe(), "fit", *args], capture_output=True, text=True,
                          timeout=300)


def test_a_batch_fit_on_the_cluster_writes_the_report_of_a_local_fit(cluster, inputs, tmp_path):
    local = _fit(str(inputs), "--out", str(tmp_path / "local"), *ARGS)
    assert local.returncode == 0, local.stderr
    remote = _fit(str(inputs), "--out", str(tmp_path / "cluster"), *ARGS,
                  "--dask-scheduler", cluster.scheduler_address)
    assert remote.returncode == 0, remote.stderr
    a = json.loads((tmp_path / "local" / "report.json").read_text())
    b = json.loads((tmp_path / "cluster" / "report.json").read_text())
    assert len(b["load_cases"]) == 3
    for x, y in zip(a["load_cases"], b["load_cases"], strict=True):
        assert x["executor"]["backend"] == "local" and y["executor"]["backend"] == "dask"
        # Bit for bit: the same seed and the same arithmetic in another process.
        for key in ("parameters", "cost_rms_N", "std_errors", "per_run", "warnings"):
            assert x[key] == y[key], key
        assert x["pso"]["best_costs"] == y["pso"]["best_costs"]
    assert a["comparison"] == b["comparison"] and a["inputs"] == b["inputs"]
    assert {lc["executor"]["worker"] for lc in b["load_cases"]} <= set(
        w for w in cluster.scheduler_info["workers"])


def test_a_batch_fit_refuses_an_unreachable_cluster_clearly(inputs, tmp_path):
    res = _fit(str(inputs), "--out", str(tmp_path / "o"), *ARGS,
               "--dask-scheduler", "tcp://127.0.0.1:9")
    assert res.returncode == 2 and "Traceback" not in res.stderr
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in res.stderr
    assert not (tmp_path / "o" / "report.json").exists()
