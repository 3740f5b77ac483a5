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
from service_helpers import (
    hitchfit_exe,
    postgres_schema_url,
    require_distributed,
    upload,
    wait_for_fit,
    write_synthetic,
)
from sqlalchemy import create_engine, text

distributed = require_distributed()

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.postgres]

ENV = {"HITCHFIT_LEASE_S": "2", "HITCHFIT_HEARTBEAT_S": "0.3",
       "HITCHFIT_PROGRESS_INTERVAL_S": "0.1", "HITCHFIT_WARM_WORKERS": "false"}
FIT = {"model": "velocity", "compare": ["legacy"], "cross_validate": True,
       "pso": {"particles": 40, "iterations": 300, "restarts": 2, "ftol": 0,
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
    # Wait until both fits are claimed and a unit runs on a worker, then SIGKILL their owners.
    deadline = time.monotonic() + 120
    while True:
        claimed = job_table("SELECT id, owner FROM fits WHERE status = 'running'")
        busy = job_table("SELECT fit_id FROM fit_units WHERE status = 'running' AND "
                         "progress > 0")
        if (len(claimed) == 2 and busy) or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert len(claimed) == 2 and busy, job_table("SELECT id, status FROM fits")
    owners = {int(r["owner"].split(":")[1]) for r in claimed}
    for server in (a, b):
        if server.proc.pid in owners:
            server.kill()
    (restarted,) = replicas(1)
    with restarted.client() as http:
        for fit_id in fits:
            done = wait_for_fit(http, fit_id, timeout_s=300)
            assert done["status"] == "succeeded", done["error"]
            assert {lc["executor"]["backend"] for lc in done["report"]["load_cases"]} == {"dask"}


# -- deploy/compose.yaml: valid, and its commands work as processes ----------------------------

COMPOSE = Path(__file__).resolve().parents[2] / "deploy" / "compose.yaml"


def _compose() -> dict:
    import yaml

    return yaml.safe_load(COMPOSE.read_text())


def test_the_compose_file_is_two_apis_postgres_a_scheduler_and_two_workers_on_one_store():
    services = _compose()["services"]
    assert sorted(services) == ["api-1", "api-2", "postgres", "scheduler", "worker-1", "worker-2"]
    hitchfit = {n: s for n, s in services.items() if n.startswith(("api", "worker"))}
    for name, svc in hitchfit.items():
        env = svc["environment"]
        assert env["HITCHFIT_DASK_SCHEDULER"] == "tcp://scheduler:8786", name
        assert env["HITCHFIT_DATABASE_URL"].startswith("postgresql+psycopg://"), name
        # The shared store: one volume at the data directory's path in every one of them.
        assert svc["volumes"] == [f"hitchfit-data:{env['HITCHFIT_DATA_DIR']}"], name
    # Only the APIs are published, on loopback; the scheduler's port never is.
    published = {n: s.get("ports", []) for n, s in services.items() if s.get("ports")}
    assert published == {"api-1": ["127.0.0.1:8000:8000"], "api-2": ["127.0.0.1:8001:8000"]}
    assert services["scheduler"]["entrypoint"] == ["dask"]
    assert {services[w]["command"][0] for w in ("worker-1", "worker-2")} == {"worker"}


def test_the_compose_commands_run_a_cluster_that_fits(pg_url, tmp_path):
    """Each service's command as a process (the image's entrypoint is ``hitchfit``), with the
    compose network's names mapped to loopback and the test's database."""
    import httpx
    from live_server import free_port

    services = _compose()["services"]
    sched_port = free_port()
    data = tmp_path / "store"

    def argv(svc: dict) -> list[str]:
        entry = [sys.executable, "-m", "dask"] if svc.get("entrypoint") == ["dask"] \
            else [hitchfit_exe()]
        return [a.replace("tcp://scheduler:8786", f"tcp://127.0.0.1:{sched_port}")
                for a in entry + list(svc["command"])]

    def env(svc: dict, **extra: str) -> dict[str, str]:
        out = {k: v for k, v in os.environ.items() if not k.startswith("HITCHFIT_")}
        for k, v in (svc.get("environment") or {}).items():
            out[k] = str(v)
        if "HITCHFIT_DATABASE_URL" in out:
            out["HITCHFIT_DATABASE_URL"] = pg_url
            out["HITCHFIT_DATA_DIR"] = str(data)
            out["HITCHFIT_DASK_SCHEDULER"] = f"tcp://127.0.0.1:{sched_port}"
        return {**out, **ENV, **extra}

    procs: list[subprocess.Popen] = []
    logs = []

    def spawn(name: str, cmd: list[str], environ: dict[str, str]) -> None:
        log = (tmp_path / f"{name}.log").open("w")
        logs.append(log)
        procs.append(subprocess.Popen(cmd, env=environ, stdout=log, stderr=subprocess.STDOUT,
                                      start_new_session=True))

    try:
        sched = argv(services["scheduler"])
        sched[sched.index("8786")] = str(sched_port)
        spawn("scheduler", [*sched, "--host", "127.0.0.1"], env(services["scheduler"]))
        for w in ("worker-1", "worker-2"):
            spawn(w, argv(services[w]), env(services[w]))
        urls = []
        for a in ("api-1", "api-2"):
            cmd = argv(services[a])
            port = free_port()
            cmd[cmd.index("--port") + 1] = str(port)
            cmd[cmd.index("--host") + 1] = "127.0.0.1"
            spawn(a, cmd, env(services[a]))
            urls.append(f"http://127.0.0.1:{port}")
        deadline = time.monotonic() + 180
        for url in urls:
            while True:
                assert time.monotonic() < deadline, [p.name for p in tmp_path.glob("*.log")]
                try:
                    body = httpx.get(f"{url}/health", timeout=2).json()
                    if body["executor"]["workers"] == 2 and body["status"] == "ok":
                        break
                except (httpx.HTTPError, KeyError, TypeError, ValueError):
                    pass
                time.sleep(0.3)
        with httpx.Client(base_url=urls[0], timeout=60) as one, \
                httpx.Client(base_url=urls[1], timeout=60) as two:
            ids = _upload(one, tmp_path, payloads=(10, 20))
            fit_id = two.post("/fits", json={"run_ids": ids, **FIT, "pso": {
                **FIT["pso"], "seed": 4}}).json()["id"]
            done = wait_for_fit(one, fit_id, timeout_s=300)
        assert done["status"] == "succeeded", done["error"]
        assert {lc["executor"]["backend"] for lc in done["report"]["load_cases"]} == {"dask"}
    finally:
        for proc in reversed(procs):
            _stop(proc)
        for log in logs:
            log.close()
