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
from service_helpers import hitchfit_exe, require_distributed, require_tool

distributed = require_distributed()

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
                        "malloc": os.environ.get("MALLOC_TRIM_THRESHOLD_"),
                        "preloaded": "optim.fit" in sys.modules}

            seen = client.run(setup)
            assert len(seen) == 2
            for got in seen.values():
                assert got == {"env": {"MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1",
                                       "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"},
                               "log_cfg": "pyswarms_logging.yaml",
                               "malloc": str(64 << 20), "preloaded": True}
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


def _private_ca(d: Path) -> dict[str, str]:
    """A CA and one certificate it signed (for the scheduler, the workers and the server),
    made with the openssl command line."""

    require_tool(("openssl",), "openssl is not installed (Debian package openssl)",
                 "HITCHFIT_REQUIRE_DASK")

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=hitchfit-ca",
        "-keyout", str(d / "ca.key"), "-out", str(d / "ca.pem"))
    ssl("req", "-newkey", "rsa:2048", "-nodes", "-subj", "/CN=hitchfit-cluster",
        "-keyout", str(d / "node.key"), "-out", str(d / "node.csr"))
    ssl("x509", "-req", "-in", str(d / "node.csr"), "-CA", str(d / "ca.pem"), "-CAkey",
        str(d / "ca.key"), "-CAcreateserial", "-days", "2", "-out", str(d / "node.pem"))
    return {"HITCHFIT_DASK_TLS_CA": str(d / "ca.pem"), "HITCHFIT_DASK_TLS_CERT": str(d / "node.pem"),
            "HITCHFIT_DASK_TLS_KEY": str(d / "node.key")}


def test_tls_to_the_scheduler_with_the_hitchfit_settings(tmp_path: Path):
    from app.executors.dask import DaskExecutor, security_from
    from app.worker import WorkerConfig

    tls = _private_ca(tmp_path)
    info = tmp_path / "scheduler.json"
    log = (tmp_path / "tls.log").open("w")
    procs = [subprocess.Popen(
        [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
         "--protocol", "tls", "--no-dashboard", "--scheduler-file", str(info),
         "--tls-ca-file", tls["HITCHFIT_DASK_TLS_CA"], "--tls-cert", tls["HITCHFIT_DASK_TLS_CERT"],
         "--tls-key", tls["HITCHFIT_DASK_TLS_KEY"]], stdout=log, stderr=log)]
    try:
        deadline = time.monotonic() + 60
        while not info.exists():
            assert time.monotonic() < deadline and procs[0].poll() is None
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        assert address.startswith("tls://")
        procs.append(subprocess.Popen([hitchfit_exe(), "worker", address], stdout=log,
                                      stderr=log, env={**os.environ, **tls}))
        executor = DaskExecutor(WorkerConfig(database_url="sqlite://", data_dir=str(tmp_path)),
                                address, security=security_from(*tls.values()))
        executor.start()
        while (why := executor.ready()) is not None and time.monotonic() < deadline + 60:
            time.sleep(0.2)
        assert why is None, why
        assert executor.describe()["workers"] == 1
        executor.shutdown(terminate=False)
        # Without the certificates the scheduler cannot be reached.
        plain = DaskExecutor(WorkerConfig(database_url="sqlite://", data_dir=str(tmp_path)),
                             address, connect_timeout_s=3)
        refused = plain.ready()
        assert refused is not None and "cannot reach the Dask scheduler" in refused
    finally:
        for proc in reversed(procs):
            _stop(proc)
        log.close()
