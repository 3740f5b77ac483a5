"""The executor contract, over both executors: the local process pool and a Dask cluster.

Each test runs two replicas (two apps on one PostgreSQL schema and one data directory): replica A
runs the fits, replica B (its runner stopped) only answers HTTP, so a cancel "from the other
replica" goes through B. The cluster is a real ``LocalCluster`` of two worker processes on
127.0.0.1 (spawned, with nannies, and hitchfit's worker preload), shared by the module's tests;
the local pool is the real process pool.

Fits are small synthetic runs (160 samples each): two payloads, so a fit has two units.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_helpers import (
    FEW_SECONDS_FIT,
    LONG_FIT,
    QUICK_FIT,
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


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, host="127.0.0.1",
                      preload=["app.executors.dask"]) as c, Client(c) as client:
        yield c, client


@pytest.fixture
def pg_url():
    yield from postgres_schema_url("hitchfit_dask")


@pytest.fixture(params=["local", "dask"])
def backend(request) -> str:
    return request.param


@pytest.fixture
def replicas(backend, pg_url, tmp_path: Path, request):
    """``(a, b)``: two apps on one database and data directory; only ``a`` runs fits."""
    opened: list[TestClient] = []

    def make(run_fits: bool, **overrides) -> TestClient:
        values = dict(data_dir=tmp_path / "data", database_url=pg_url, workers=1,
                      progress_interval_s=0.05, warm_workers=False, lease_s=3.0,
                      heartbeat_s=0.3)
        if backend == "dask":
            _, client = request.getfixturevalue("cluster")
            values["dask_scheduler"] = client.scheduler.address
        values.update(overrides)
        c = TestClient(create_app(Settings(**values)))
        c.__enter__()
        opened.append(c)
        if not run_fits:
            c.portal.call(c.app.state.services.runner.stop)
        return c

    def start(**overrides):
        return make(True, **overrides), make(False)

    yield start
    for c in reversed(opened):
        c.__exit__(None, None, None)


@pytest.fixture
def runs(tmp_path: Path):
    """``runs(client)`` -> ids of four uploaded runs, two payloads at two speeds (their files in
    ``tmp_path / "inputs"``)."""
    inputs = tmp_path / "inputs"

    def make(client) -> list[str]:
        ids = []
        for p in (10, 20):
            for v in (60, 80):
                paths = write_synthetic(inputs, f"BR{p:02d}{v:03d}", p * 1000, v, seed=p + v)
                ids.append(upload(client, [(f.name, f.read_bytes()) for f in paths]).json()["id"])
        return ids

    return make


def _db(pg_url):
    return create_engine(pg_url)


def _wait_status(client, fit_id: str, statuses, timeout_s: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.get(f"/fits/{fit_id}").json()
        if body["status"] in statuses or time.monotonic() > deadline:
            return body
        time.sleep(0.05)


def test_happy_path_progress_rises_and_each_load_case_says_where_it_ran(replicas, runs, backend,
                                                                       request, pg_url):
    a, b = replicas()
    ids = runs(a)
    fit_id = b.post("/fits", json={"run_ids": ids, **FEW_SECONDS_FIT}).json()["id"]
    seen = []
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        body = b.get(f"/fits/{fit_id}").json()
        seen.append(body["progress"])
        if body["status"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.05)
    body = wait_for_fit(b, fit_id)
    assert body["status"] == "succeeded", body.get("error")
    assert seen == sorted(seen), "progress went down"
    assert len({p for p in seen if 0 < p < 1}) >= 2, f"no progress between 0 and 1: {seen}"
    where = [lc["executor"] for lc in body["report"]["load_cases"]]
    assert [w["backend"] for w in where] == [backend, backend]
    if backend == "dask":
        _, client = request.getfixturevalue("cluster")
        assert {w["worker"] for w in where} <= set(client.scheduler_info()["workers"])
        engine = _db(pg_url)
        with engine.connect() as conn:
            units = conn.execute(text("SELECT status, result IS NULL FROM fit_units WHERE "
                                      "fit_id = :i"), {"i": fit_id}).all()
        engine.dispose()
        # One row per load case, done; their results served the report and are gone.
        assert [tuple(u) for u in units] == [("done", True), ("done", True)]
    else:
        assert all(w["worker"].isdigit() for w in where)
    health = a.get("/health").json()
    assert health["executor"]["backend"] == backend and health["executor"]["ok"]


def test_cancel_queued_and_running_from_the_other_replica(replicas, runs, backend):
    a, b = replicas(dask_max_fits=1)  # (the local pool has one worker)
    ids = runs(a)
    running = b.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
    assert _wait_status(b, running, ("running",))["status"] == "running"
    queued = b.post("/fits", json={"run_ids": ids, **LONG_FIT, "single_group": True}).json()["id"]
    time.sleep(0.5)
    assert b.get(f"/fits/{queued}").json()["status"] == "queued"
    assert b.delete(f"/fits/{queued}").status_code in (200, 202)
    assert b.get(f"/fits/{queued}").json()["status"] == "cancelled"

    # Wait until the fit is really iterating (its units started), then cancel through B.
    deadline = time.monotonic() + 60
    while b.get(f"/fits/{running}").json()["progress"] <= 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    t0 = time.monotonic()
    assert b.delete(f"/fits/{running}").status_code in (200, 202)
    body = _wait_status(b, running, ("cancelled", "failed", "succeeded"), timeout_s=10)
    took = time.monotonic() - t0
    assert body["status"] == "cancelled", body
    assert took < 2.5, f"the running fit took {took:.2f} s to stop"
    # The queued one never ran.
    assert b.get(f"/fits/{queued}").json()["started_at"] is None


def _kill_a_worker(backend: str, pg_url: str, fit_id: str, request) -> None:
    engine = _db(pg_url)
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            with engine.connect() as conn:
                if backend == "local":
                    pid = conn.execute(text("SELECT worker_pid FROM fits WHERE id = :i AND "
                                            "progress > 0.05"), {"i": fit_id}).scalar()
                    if pid:
                        os.kill(pid, signal.SIGKILL)
                        return
                else:
                    addr = conn.execute(text("SELECT worker FROM fit_units WHERE fit_id = :i AND "
                                             "status = 'running' AND progress > 0.05 ORDER BY unit "
                                             "LIMIT 1"), {"i": fit_id}).scalar()
                    if addr:
                        _, client = request.getfixturevalue("cluster")
                        pid = client.run(os.getpid, workers=[addr])[addr]
                        os.kill(pid, signal.SIGKILL)
                        return
            time.sleep(0.02)
    finally:
        engine.dispose()
    pytest.fail("the fit never got going")


def test_worker_sigkill_mid_fit_reruns_the_unit_or_fails_clearly(replicas, runs, backend,
                                                                 pg_url, request):
    a, b = replicas()
    ids = runs(a)
    fit_id = b.post("/fits", json={"run_ids": ids, **FEW_SECONDS_FIT}).json()["id"]
    _kill_a_worker(backend, pg_url, fit_id, request)
    body = wait_for_fit(b, fit_id, timeout_s=180)
    if backend == "dask":
        # The scheduler re-ran the lost unit on a worker; the fit does not notice.
        assert body["status"] == "succeeded", body.get("error")
        engine = _db(pg_url)
        with engine.connect() as conn:
            attempts = [r[0] for r in conn.execute(text(
                "SELECT attempt FROM fit_units WHERE fit_id = :i ORDER BY unit"), {"i": fit_id})]
        engine.dispose()
        assert max(attempts) >= 2, attempts
    else:
        assert body["status"] == "failed"
        assert "worker process died" in body["error"]


def test_the_report_equals_a_local_fit_with_the_same_seed(replicas, runs, tmp_path):
    from app.cli.fit import load_runs
    from optim.fit import fit_runs
    from optim.options import FitOptions

    a, b = replicas()
    ids = runs(a)
    request = {"run_ids": ids, **FEW_SECONDS_FIT}
    body = wait_for_fit(b, b.post("/fits", json=request).json()["id"], timeout_s=180)
    assert body["status"] == "succeeded", body.get("error")
    served = body["report"]

    local = fit_runs(load_runs([tmp_path / "inputs"]),
                     FitOptions.from_dict(served["settings"])).to_dict()
    assert [lc["payload_kg"] for lc in served["load_cases"]] == \
        [lc["payload_kg"] for lc in local["load_cases"]]
    for mine, ref in zip(served["load_cases"], local["load_cases"], strict=True):
        # Bit for bit: the same seed, the same arithmetic, whichever process ran it.
        assert mine["parameters"] == ref["parameters"]
        assert mine["cost_rms_N"] == ref["cost_rms_N"]
        assert mine["pso"]["best_costs"] == ref["pso"]["best_costs"]
        assert [f["parameters"] for f in mine["cross_validation"]] == \
            [f["parameters"] for f in ref["cross_validation"]]
    assert served["comparison"] == local["comparison"]
    assert served["model_choice"] == local["model_choice"]


def test_a_mismatched_cluster_gets_no_fits_and_health_says_why(pg_url, tmp_path, runs, cluster,
                                                               monkeypatch):
    from app.executors.dask import DaskExecutor, versions

    real = versions()
    monkeypatch.setattr(DaskExecutor, "local_versions",
                        staticmethod(lambda: {**real, "hitchfit": "9.9.9"}))
    _, client = cluster
    settings = Settings(data_dir=tmp_path / "data", database_url=pg_url, progress_interval_s=0.05,
                        dask_scheduler=client.scheduler.address, lease_s=3.0, heartbeat_s=0.3)
    with TestClient(create_app(settings)) as c:
        fit_id = c.post("/fits", json={"run_ids": runs(c), **QUICK_FIT}).json()["id"]
        time.sleep(2.0)
        assert c.get(f"/fits/{fit_id}").json()["status"] == "queued"
        health = c.get("/health")
        assert health.status_code == 503
        error = health.json()["executor"]["error"]
        assert "hitchfit 9.9.9" in error and f"hitchfit {real['hitchfit']}" in error


def test_the_model_across_payloads_is_one_more_unit_reading_every_run(replicas, runs, backend,
                                                                     pg_url, tmp_path):
    """payload_model linear couples the load cases: its unit reads every run, the others one
    load case each; the report equals a local fit's, the lines included."""
    from app.cli.fit import load_runs
    from optim.fit import fit_runs
    from optim.options import FitOptions

    a, b = replicas()
    ids = runs(a)
    body = wait_for_fit(b, b.post("/fits", json={"run_ids": ids, **QUICK_FIT,
                                                 "payload_model": "linear"}).json()["id"],
                        timeout_s=180)
    assert body["status"] == "succeeded", body.get("error")
    served = body["report"]
    across = served["across_payload"]
    assert across["payloads_kg"] == [10000, 20000] and len(across["fit"]["runs"]) == 4
    assert across["fit"]["executor"]["backend"] == backend
    if backend == "dask":
        engine = _db(pg_url)
        with engine.connect() as conn:
            units = conn.execute(text("SELECT unit, run_ids FROM fit_units WHERE fit_id = :i "
                                      "ORDER BY unit"), {"i": body["id"]}).all()
        engine.dispose()
        assert [len(u.run_ids) for u in units] == [2, 2, 4]
    local = fit_runs(load_runs([tmp_path / "inputs"]),
                     FitOptions.from_dict(served["settings"])).to_dict()
    assert across["fit"]["parameters"] == local["across_payload"]["fit"]["parameters"]
    assert [lc["parameters"] for lc in served["load_cases"]] == \
        [lc["parameters"] for lc in local["load_cases"]]
