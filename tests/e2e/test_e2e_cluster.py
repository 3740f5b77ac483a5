"""A cluster on one machine, all real processes on 127.0.0.1: a ``dask scheduler``, two
``hitchfit worker`` processes, and two ``hitchfit serve`` replicas on one PostgreSQL database and
one data directory (the shared store). Upload through one replica, fit through the other, the
load cases spread over both workers; SIGKILL the replica whose fits run on the cluster, start
it again: the fits finish ``succeeded``.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from service_helpers import hitchfit_exe, postgres_schema_url, upload, wait_for_fit, write_synthetic
from sqlalchemy import create_engine, text

pytest.importorskip("distributed",
                    reason="dask[distributed] is not installed (pip install -e '.[dask]')")

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.postgres]

ENV = {"HITCHFIT_LEASE_S": "2", "HITCHFIT_HEARTBEAT_S": "0.3",
       "HITCHFIT_PROGRESS_INTERVAL_S": "0.1", "HITCHFIT_WARM_WORKERS": "false"}
FIT = {"model": "velocity", "compare": ["legacy"], "cross_validate": True,
       "pso": {"particles": 40, "iterations": 150, "restarts": 2, "ftol": 0,
               "stall_iterations": 1000}}


def _group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        _group(proc, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            _group(proc, signal.SIGKILL)
            proc.wait(timeout=10)
    _group(proc, signal.SIGKILL)  # what the process left behind (its nannies' workers)


@pytest.fixture
def cluster(tmp_path: Path):
    """A ``dask scheduler`` and two ``hitchfit worker`` processes; yields the address."""
    from distributed import Client

    info = tmp_path / "scheduler.json"
    logs = tmp_path / "cluster-logs"
    logs.mkdir()
    procs: list[subprocess.Popen] = []
    opened = []

    def spawn(name: str, cmd: list[str]) -> None:
        log = (logs / f"{name}.log").open("w")
        opened.append(log)
        procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True))

    try:
        spawn("scheduler", [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
                            "--port", "0", "--no-dashboard", "--scheduler-file", str(info)])
        deadline = time.monotonic() + 60
        while not info.exists():
            assert time.monotonic() < deadline, (logs / "scheduler.log").read_text()
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        for i in (1, 2):
            spawn(f"worker{i}", [hitchfit_exe(), "worker", address, "--nworkers", "1",
                                 "--memory-limit", "1GB"])
        with Client(address, timeout=30) as client:
            client.wait_for_workers(2, timeout=120)
        yield address
    finally:
        for proc in reversed(procs):
            _stop(proc)
        for log in opened:
            log.close()


@pytest.fixture
def pg_url():
    yield from postgres_schema_url("hitchfit_cluster")


@pytest.fixture
def job_table(pg_url):
    engine = create_engine(pg_url)

    def rows(sql: str, **params):
        with engine.connect() as conn:
            return [dict(r) for r in conn.execute(text(sql), params).mappings()]

    yield rows
    engine.dispose()


@pytest.fixture
def replicas(start_server, pg_url, cluster, tmp_path: Path):
    data = tmp_path / "shared-data"

    def start(n: int = 2):
        return [start_server(data_dir=data, HITCHFIT_DATABASE_URL=pg_url,
                             args=["--dask-scheduler", cluster], **ENV) for _ in range(n)]

    return start


def _upload(http, tmp_path: Path, payloads=(10, 20, 30, 40)) -> list[str]:
    ids = []
    for p in payloads:
        for v in (60, 80):
            paths = write_synthetic(tmp_path / "runs", f"BR{p:02d}{v:03d}", p * 1000, v,
                                    seed=p + v)
            ids.append(upload(http, [(f.name, f.read_bytes()) for f in paths]).json()["id"])
    return ids


def test_upload_on_one_replica_fit_on_the_other_load_cases_spread_over_both_workers(
        replicas, cluster, tmp_path):
    from distributed import Client

    a, b = replicas(2)
    with a.client() as http_a, b.client() as http_b:
        health = http_b.get("/health").json()
        assert health["executor"]["backend"] == "dask"
        assert health["executor"]["scheduler"] == cluster
        assert health["executor"]["workers"] == 2 and health["executor"]["ok"]
        ids = _upload(http_a, tmp_path)
        fit_id = http_b.post("/fits", json={"run_ids": ids, **FIT, "pso": {
            **FIT["pso"], "seed": 1}}).json()["id"]
        done = wait_for_fit(http_a, fit_id, timeout_s=300)
        assert done["status"] == "succeeded", done["error"]
        where = {lc["executor"]["worker"] for lc in done["report"]["load_cases"]}
        with Client(cluster, timeout=30) as client:
            workers = set(client.scheduler_info(n_workers=-1)["workers"])
        assert where == workers, (where, workers)
        assert http_b.get(f"/fits/{fit_id}/report", params={"format": "md"}).status_code == 200


def test_a_replica_killed_while_its_fits_run_on_the_cluster_loses_nothing(
        replicas, job_table, tmp_path):
    a, b = replicas(2)
    with a.client() as http:
        ids = _upload(http, tmp_path, payloads=(10, 20))
        fits = [http.post("/fits", json={"run_ids": ids, **FIT, "pso": {
            **FIT["pso"], "seed": s}}).json()["id"] for s in (1, 2)]
    # Wait until a unit of each fit runs on a worker, then SIGKILL the fits' owner.
    deadline = time.monotonic() + 120
    while True:
        running = job_table("SELECT DISTINCT f.id, f.owner FROM fits f JOIN fit_units u ON "
                            "u.fit_id = f.id WHERE f.status = 'running' AND u.status = 'running' "
                            "AND u.progress > 0")
        if len(running) == 2 or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert len(running) == 2, job_table("SELECT * FROM fits")
    owners = {int(r["owner"].split(":")[1]) for r in running}
    for server in (a, b):
        if server.proc.pid in owners:
            server.kill()
    (restarted,) = replicas(1)
    with restarted.client() as http:
        for fit_id in fits:
            done = wait_for_fit(http, fit_id, timeout_s=300)
            assert done["status"] == "succeeded", done["error"]
            assert {lc["executor"]["backend"] for lc in done["report"]["load_cases"]} == {"dask"}
