"""The cluster's remaining faults, on real processes on 127.0.0.1: a ``dask scheduler`` and
``hitchfit worker`` processes, apps on one PostgreSQL schema and one data directory.

- the scheduler SIGKILLed mid-fit and a new one started on the same address (its workers, which
  exit when they lose their scheduler, started again as a supervisor would): the server sees its
  units' futures cancelled, gives the fit back to the queue, and it is run again and succeeds;
- a fit whose units wait in the scheduler's queue (the workers busy with another fit) is
  cancelled at once from the other replica; the running one stops within seconds;
- a fit whose units wait in the queue while no replica renews its lease (its server stopped) is
  not reaped: the other replica sees its units on the scheduler and extends the lease, and the
  fit runs and succeeds on its first claim.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_helpers import (
    FEW_SECONDS_FIT,
    LONG_FIT,
    QUICK_FIT,
    free_port,
    hitchfit_exe,
    postgres_schema_url,
    require_distributed,
    upload,
    wait_for_fit,
    write_synthetic,
)
from sqlalchemy import create_engine, text

from app.main import create_app
from app.settings import Settings

distributed = require_distributed()

pytestmark = [pytest.mark.postgres, pytest.mark.slow]


def _group(proc: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


class Cluster:
    """A scheduler on a fixed loopback port and ``hitchfit worker --nworkers 2``."""

    def __init__(self, logs: Path):
        self.port = free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.logs = logs
        self.scheduler: subprocess.Popen | None = None
        self.workers: subprocess.Popen | None = None
        self._n = 0

    def _spawn(self, name: str, cmd: list[str]) -> subprocess.Popen:
        self._n += 1
        log = (self.logs / f"{self._n:02d}-{name}.log").open("w")
        try:
            return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                                    start_new_session=True)
        finally:
            log.close()

    def start_scheduler(self) -> None:
        self.scheduler = self._spawn("scheduler", [
            sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1",
            "--port", str(self.port), "--no-dashboard"])

    def start_workers(self) -> None:
        self.workers = self._spawn("workers", [hitchfit_exe(), "worker", self.address,
                                               "--nworkers", "2", "--memory-limit", "1GB"])
        from distributed import Client

        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)

    def kill_scheduler(self) -> None:
        _group(self.scheduler, signal.SIGKILL)
        self.scheduler.wait(timeout=10)

    def stop(self) -> None:
        for proc in (self.workers, self.scheduler):
            if proc is not None and proc.poll() is None:
                _group(proc, signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=20)
            if proc is not None:
                _group(proc, signal.SIGKILL)  # what it left behind (its nannies' workers)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=10)


@pytest.fixture
def cluster(tmp_path: Path):
    logs = tmp_path / "cluster-logs"
    logs.mkdir()
    c = Cluster(logs)
    try:
        c.start_scheduler()
        c.start_workers()
        yield c
    finally:
        c.stop()


@pytest.fixture
def pg_url():
    yield from postgres_schema_url("hitchfit_faults")


@pytest.fixture
def apps(pg_url, tmp_path: Path, cluster):
    """``apps(run_fits)`` -> a TestClient on the job table and data directory; a replica whose
    runner is stopped only answers HTTP."""
    opened: list[TestClient] = []

    def make(run_fits: bool = True, **overrides) -> TestClient:
        values = dict(data_dir=tmp_path / "data", database_url=pg_url, workers=1,
                      progress_interval_s=0.05, warm_workers=False, lease_s=3.0,
                      heartbeat_s=0.3, dask_scheduler=cluster.address)
        values.update(overrides)
        c = TestClient(create_app(Settings(**values)))
        c.__enter__()
        opened.append(c)
        if not run_fits:
            c.portal.call(c.app.state.services.runner.stop)
        return c

    yield make
    for c in reversed(opened):
        c.__exit__(None, None, None)


def _runs(client, tmp_path: Path) -> list[str]:
    ids = []
    for p in (10, 20):
        for v in (60, 80):
            paths = write_synthetic(tmp_path / "inputs", f"BR{p:02d}{v:03d}", p * 1000, v,
                                    seed=p + v)
            ids.append(upload(client, [(f.name, f.read_bytes()) for f in paths]).json()["id"])
    return ids


def _start(client, run_ids, options) -> str:
    resp = client.post("/fits", json={"run_ids": run_ids, **options})
    assert resp.status_code == 202, resp.text
    return resp.json()["id"]


def _row(engine, fit_id: str) -> dict:
    with engine.connect() as conn:
        return dict(conn.execute(text("SELECT status, attempt, leases_lost, error FROM fits "
                                      "WHERE id = :i"), {"i": fit_id}).mappings().one())


def _units(engine, fit_id: str) -> list[str]:
    with engine.connect() as conn:
        return list(conn.execute(text(
            "SELECT u.status FROM fit_units u JOIN fits f ON f.id = u.fit_id "
            "AND f.attempt = u.fit_attempt WHERE u.fit_id = :i ORDER BY u.unit"),
            {"i": fit_id}).scalars())


def _until(what, predicate, timeout_s: float = 90.0, poll_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(poll_s)


def test_scheduler_killed_mid_fit_the_fit_runs_again_and_succeeds(apps, cluster, pg_url,
                                                                   tmp_path):
    engine = create_engine(pg_url)
    client = apps()
    fit_id = _start(client, _runs(client, tmp_path), FEW_SECONDS_FIT)
    _until("a unit running", lambda: "running" in _units(engine, fit_id))
    first = _row(engine, fit_id)

    t0 = time.monotonic()
    cluster.kill_scheduler()
    # Meanwhile the fit is back in the queue, never left running on a cluster that lost it.
    _until("the fit given back", lambda: _row(engine, fit_id)["status"] == "queued", 30, 0.05)
    queued_s = time.monotonic() - t0
    # The workers exit once their scheduler is gone; a supervisor starts everything again.
    with contextlib.suppress(subprocess.TimeoutExpired):
        cluster.workers.wait(timeout=60)
    _group(cluster.workers, signal.SIGKILL)
    cluster.start_scheduler()
    cluster.start_workers()

    fit = wait_for_fit(client, fit_id, timeout_s=240)
    print(f"queued again {queued_s:.2f} s after the scheduler's SIGKILL; succeeded "
          f"{time.monotonic() - t0:.1f} s after it (new scheduler and workers included)")
    assert fit["status"] == "succeeded", fit
    after = _row(engine, fit_id)
    assert after["attempt"] > first["attempt"]  # claimed again after the loss
    assert {lc["executor"]["backend"] for lc in fit["report"]["load_cases"]} == {"dask"}
    engine.dispose()


def test_cancel_of_a_fit_whose_units_wait_in_the_scheduler_queue(apps, pg_url, tmp_path):
    engine = create_engine(pg_url)
    a, b = apps(), apps(run_fits=False)
    run_ids = _runs(b, tmp_path)
    busy = _start(b, run_ids, LONG_FIT)  # two units: both workers
    _until("both units running", lambda: _units(engine, busy) == ["running", "running"])
    waiting = _start(b, run_ids, QUICK_FIT)
    _until("its units queued on the cluster",
           lambda: _row(engine, waiting)["status"] == "running"
           and _units(engine, waiting) == ["queued", "queued"])

    t0 = time.monotonic()
    resp = b.delete(f"/fits/{waiting}")  # the other replica
    assert resp.status_code == 200 and resp.json()["status"] == "cancelled", resp.text
    resp = b.delete(f"/fits/{busy}")
    assert resp.status_code == 202, resp.text
    assert wait_for_fit(b, busy, timeout_s=30)["status"] == "cancelled"
    stopped_s = time.monotonic() - t0
    # The queued units ran once the workers were free, found the fit cancelled and did nothing.
    time.sleep(2)
    assert _row(engine, waiting)["status"] == "cancelled"
    assert b.get(f"/fits/{waiting}").json()["status"] == "cancelled"
    print(f"running fit stopped {stopped_s:.2f} s after the cancels")
    a.get("/health")
    engine.dispose()


def test_units_queued_on_the_cluster_keep_their_fit_when_no_replica_renews_it(apps, pg_url,
                                                                              tmp_path):
    engine = create_engine(pg_url)
    a = apps()
    run_ids = _runs(a, tmp_path)
    busy = _start(a, run_ids, LONG_FIT)
    _until("both units running", lambda: _units(engine, busy) == ["running", "running"])
    waiting = _start(a, run_ids, QUICK_FIT)
    _until("its units queued on the cluster",
           lambda: _row(engine, waiting)["status"] == "running"
           and _units(engine, waiting) == ["queued", "queued"])
    # Its server stops renewing (the fits stay on the cluster, as after a SIGKILL).
    a.portal.call(a.app.state.services.runner.stop)
    b = apps()  # the other replica: its reaper runs every 0.3 s
    time.sleep(3.0 * 3)  # three leases
    row = _row(engine, waiting)
    assert row["status"] == "running" and row["attempt"] == 1 and row["leases_lost"] == 0, row
    assert _row(engine, busy)["attempt"] == 1  # its units renew it themselves

    assert b.delete(f"/fits/{busy}").status_code == 202
    assert wait_for_fit(b, busy, timeout_s=30)["status"] == "cancelled"
    fit = wait_for_fit(b, waiting, timeout_s=120)
    assert fit["status"] == "succeeded", fit
    row = _row(engine, waiting)
    assert row["attempt"] == 1 and row["leases_lost"] == 0, row
    engine.dispose()
