"""``hitchfit worker``: real ``dask scheduler`` and ``hitchfit worker`` processes on 127.0.0.1,
what the worker processes are set up with, and the server's refusal of a cluster whose versions
differ from its own."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_helpers import hitchfit_exe

distributed = pytest.importorskip(
    "distributed", reason="dask[distributed] is not installed (pip install -e '.[dask]')")

pytestmark = pytest.mark.slow


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


@pytest.fixture
def scheduler(tmp_path: Path):
    """A ``dask scheduler`` process on 127.0.0.1; yields its address."""
    info = tmp_path / "scheduler.json"
    log = (tmp_path / "scheduler.log").open("w")
    proc = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
                             "--port", "0", "--no-dashboard", "--scheduler-file", str(info)],
                            stdout=subprocess.DEVNULL, stderr=log)
    try:
        deadline = time.monotonic() + 60
        while not info.exists() and time.monotonic() < deadline:
            assert proc.poll() is None, (tmp_path / "scheduler.log").read_text()
            time.sleep(0.1)
        yield json.loads(info.read_text())["address"]
    finally:
        _stop(proc)
        log.close()


def test_hitchfit_worker_starts_single_threaded_prepared_workers(scheduler, tmp_path: Path):
    from distributed import Client

    log = (tmp_path / "worker.log").open("w")
    proc = subprocess.Popen([hitchfit_exe(), "worker", scheduler, "--nworkers", "2",
                             "--memory-limit", "1GB"], stdout=log, stderr=log)
    try:
        with Client(scheduler, timeout=30) as client:
            client.wait_for_workers(2, timeout=90)
            workers = client.scheduler_info(n_workers=-1)["workers"]
            assert [w["nthreads"] for w in workers.values()] == [1, 1]

            def setup() -> dict:
                return {"env": {k: os.environ.get(k) for k in (
                            "MPLBACKEND", "OMP_NUM_THREADS", "MKL_NUM_THREADS",
                            "OPENBLAS_NUM_THREADS")},
                        "log_cfg": Path(os.environ.get("LOG_CFG", "")).name,
                        "preloaded": "optim.fit" in sys.modules}

            seen = client.run(setup)
            assert len(seen) == 2
            for got in seen.values():
                assert got == {"env": {"MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1",
                                       "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"},
                               "log_cfg": "pyswarms_logging.yaml", "preloaded": True}
    finally:
        _stop(proc)
        log.close()


def test_hitchfit_worker_refuses_a_bad_address_and_partial_tls(monkeypatch):
    bad = subprocess.run([hitchfit_exe(), "worker", "127.0.0.1:8786"], capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "tcp://" in bad.stderr and "Traceback" not in bad.stderr
    env = {**os.environ, "HITCHFIT_DASK_TLS_CA": "/nowhere/ca.pem"}
    tls = subprocess.run([hitchfit_exe(), "worker", "tls://127.0.0.1:8786"], capture_output=True,
                         text=True, timeout=60, env=env)
    assert tls.returncode == 2 and "HITCHFIT_DASK_TLS_CERT" in tls.stderr


def test_a_cluster_with_other_versions_is_refused_naming_both(scheduler, tmp_path: Path,
                                                             monkeypatch):
    from app.executors import dask as dask_executor
    from app.worker import WorkerConfig

    log = (tmp_path / "worker.log").open("w")
    proc = subprocess.Popen([hitchfit_exe(), "worker", scheduler], stdout=log, stderr=log)
    try:
        real = dask_executor.versions()
        executor = dask_executor.DaskExecutor(
            WorkerConfig(database_url="sqlite://", data_dir=str(tmp_path)), scheduler)
        executor.start()
        deadline = time.monotonic() + 90
        while executor.ready() and "no Dask worker" in executor.ready() \
                and time.monotonic() < deadline:
            time.sleep(0.2)
        assert executor.ready() is None
        # This server now says it runs another numpy: the workers' (real) one differs.
        monkeypatch.setattr(executor, "local_versions", lambda: {**real, "numpy": "0.0.1"})
        executor._checked = None
        why = executor.ready()
        assert why is not None and "refusing" in why
        assert f"numpy {real['numpy']}" in why and "numpy 0.0.1" in why
        health = executor.describe()
        assert health["ok"] is False and health["error"] == why
        executor.shutdown(terminate=False)
    finally:
        _stop(proc)
        log.close()
