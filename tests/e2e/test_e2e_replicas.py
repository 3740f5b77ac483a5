"""Several ``hitchfit serve`` replicas on one PostgreSQL database and one data directory: leases,
reaping, fencing and cancel across replicas, with real processes killed on loopback; and a
second server on one SQLite database refused.

Lease settings of a second or two keep the waits short; every fit stops itself after a time
budget of a few seconds, so a re-run finishes on its own.
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest
from live_server import free_port, server_env
from service_helpers import (
    LONG_FIT,
    hitchfit_exe,
    postgres_schema_url,
    upload,
    wait_for_fit,
    write_synthetic,
)
from sqlalchemy import create_engine, text

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

LEASES = {"HITCHFIT_LEASE_S": "2", "HITCHFIT_HEARTBEAT_S": "0.3",
          "HITCHFIT_FIT_TIME_BUDGET_S": "6", "HITCHFIT_PROGRESS_INTERVAL_S": "0.1",
          "HITCHFIT_WARM_WORKERS": "false"}


@pytest.fixture
def pg_url():
    """A PostgreSQL schema of its own (skipped without a server, failed with
    ``HITCHFIT_REQUIRE_POSTGRES=1``)."""
    yield from postgres_schema_url("hitchfit_e2e")


@pytest.fixture
def replicas(start_server, pg_url, tmp_path):
    """``replicas(n, **env)`` -> n servers on one database and one data directory."""
    data = tmp_path / "shared-data"

    def start(n: int = 2, **env: str):
        return [start_server(data_dir=data, HITCHFIT_DATABASE_URL=pg_url, **{**LEASES, **env})
                for _ in range(n)]

    return start


@pytest.fixture
def job_table(pg_url):
    """``job_table(fit_id)`` -> the fit's lease columns, read from the database."""
    engine = create_engine(pg_url)

    def row(fit_id: str) -> dict:
        with engine.connect() as conn:
            return dict(conn.execute(text(
                "SELECT status, owner, attempt, leases_lost, error FROM fits WHERE id = :i"),
                {"i": fit_id}).mappings().one())

    yield row
    engine.dispose()


def _upload_runs(http, tmp_path: Path) -> list[str]:
    ids = []
    for speed in (60, 80):
        paths = write_synthetic(tmp_path / "runs", f"BR10{speed:03d}", 10000, speed)
        ids.append(upload(http, [(p.name, p.read_bytes()) for p in paths]).json()["id"])
    return ids


def _running_on(servers, job_table, http, fit_id: str, attempt: int, timeout_s: float = 120):
    """Wait until the fit runs under claim ``attempt`` with progress; returns its owner."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        row = job_table(fit_id)
        body = http.get(f"/fits/{fit_id}").json()
        if row["status"] == "running" and row["attempt"] == attempt and body["progress_detail"]:
            pid = int(row["owner"].split(":")[1])
            owner = [s for s in servers if s.proc.pid == pid]
            assert owner, (row, [s.proc.pid for s in servers])
            return owner[0]
        assert row["status"] in ("queued", "running"), row
        time.sleep(0.1)
    pytest.fail(f"fit {fit_id} did not run under attempt {attempt}: {job_table(fit_id)}")


def test_upload_on_one_fit_on_the_other_and_a_killed_owner_s_fit_finished_elsewhere(
        replicas, job_table, tmp_path):
    a, b = replicas(2)
    with a.client() as http_a, b.client() as http_b:
        ids = _upload_runs(http_a, tmp_path)
        assert sorted(r["id"] for r in http_b.get("/runs").json()) == sorted(ids)
        fit_id = http_b.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
        owner = _running_on([a, b], job_table, http_a, fit_id, attempt=1)
        other = b if owner is a else a
        # Progress written by the owner's worker is visible through either replica.
        assert http_a.get(f"/fits/{fit_id}").json()["progress_detail"] is not None
        assert http_b.get(f"/fits/{fit_id}").json()["progress_detail"] is not None
        owner.kill()
    with other.client() as http:
        done = wait_for_fit(http, fit_id, timeout_s=180)
        assert done["status"] == "succeeded", done["error"]
        assert http.get(f"/fits/{fit_id}/report", params={"format": "md"}).status_code == 200
    row = job_table(fit_id)
    assert (row["attempt"], row["leases_lost"], row["owner"]) == (2, 1, None)


def test_an_owner_killed_on_every_attempt_fails_the_fit_with_the_reason(
        replicas, start_server, job_table, tmp_path):
    servers = replicas(2, HITCHFIT_MAX_ATTEMPTS="2")
    with servers[0].client() as http:
        ids = _upload_runs(http, tmp_path)
        fit_id = http.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
        for attempt in (1, 2):
            owner = _running_on(servers, job_table, http, fit_id, attempt=attempt)
            owner.kill()
            servers.remove(owner)
            # Keep two replicas alive: the killed one comes back (with no claim of its own).
            servers += replicas(1, HITCHFIT_MAX_ATTEMPTS="2")
            http.close()
            http = servers[0].client()
        done = wait_for_fit(http, fit_id, timeout_s=120)
        http.close()
    assert done["status"] == "failed"
    assert "started 2 time(s)" in done["error"] and "lost" in done["error"]
    row = job_table(fit_id)
    assert (row["attempt"], row["leases_lost"], row["owner"]) == (2, 2, None)


def test_restarting_a_replica_leaves_the_other_s_running_fit_alone(replicas, job_table,
                                                                  tmp_path):
    # A budget long enough for the fit to outlive two start-ups of the other replica.
    a, b = replicas(2, HITCHFIT_FIT_TIME_BUDGET_S="40")
    with a.client() as http_a:
        ids = _upload_runs(http_a, tmp_path)
        fit_id = http_a.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
        owner = _running_on([a, b], job_table, http_a, fit_id, attempt=1)
    idle = b if owner is a else a
    idle.kill()  # SIGKILL ...
    (restarted,) = replicas(1)
    restarted.stop()  # ... and SIGTERM: neither start-up nor shutdown touches the fit
    (again,) = replicas(1)
    row = job_table(fit_id)
    assert (row["status"], row["attempt"], row["leases_lost"]) == ("running", 1, 0)
    assert int(row["owner"].split(":")[1]) == owner.proc.pid
    with again.client() as http:
        done = wait_for_fit(http, fit_id, timeout_s=120)
    assert done["status"] == "succeeded", done["error"]
    row = job_table(fit_id)
    assert (row["attempt"], row["leases_lost"]) == (1, 0)


def test_cancel_through_the_other_replica(replicas, job_table, tmp_path):
    a, b = replicas(2)
    with a.client() as http_a, b.client() as http_b:
        ids = _upload_runs(http_a, tmp_path)
        fit_id = http_a.post("/fits", json={"run_ids": ids, **LONG_FIT,
                                             "pso": {**LONG_FIT["pso"], "seed": 3}}).json()["id"]
        owner = _running_on([a, b], job_table, http_a, fit_id, attempt=1)
        other = http_b if owner is a else http_a
        r = other.delete(f"/fits/{fit_id}")
        assert r.status_code in (200, 202), r.text
        done = wait_for_fit(other, fit_id, timeout_s=30)
    assert done["status"] == "cancelled"
    assert job_table(fit_id)["attempt"] == 1


def test_many_fits_over_two_replicas_each_run_once(replicas, job_table, tmp_path):
    a, b = replicas(2)
    quick = {"model": "velocity", "compare": [], "cross_validate": False,
             "pso": {"particles": 8, "iterations": 10, "restarts": 1}}
    with a.client() as http_a, b.client() as http_b:
        ids = _upload_runs(http_a, tmp_path)
        fits = [http.post("/fits", json={"run_ids": ids, **quick,
                                         "pso": {**quick["pso"], "seed": i}}).json()["id"]
                for i, http in enumerate([http_a, http_b] * 4)]
        for fit_id in fits:
            assert wait_for_fit(http_a, fit_id, timeout_s=180)["status"] == "succeeded"
    # One claim each: no fit was ever taken by both dispatchers.
    assert [job_table(f)["attempt"] for f in fits] == [1] * len(fits)


def test_a_second_server_on_one_sqlite_database_is_refused(start_server, tmp_path):
    first = start_server()
    work = tmp_path / "work"
    proc = subprocess.run([hitchfit_exe(), "serve", "--port", str(free_port())], cwd=work,
                          env=server_env(first.data_dir), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode != 0
    out = proc.stdout + proc.stderr
    assert "another hitchfit server" in out and "SQLite serves one server process" in out
    assert "PostgreSQL" in out
    assert "Traceback" not in out and out.startswith("hitchfit serve: error: ")
    with first.client() as http:  # the first one is untouched
        assert http.get("/health").status_code == 200
