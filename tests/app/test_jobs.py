"""The job machinery: crash recovery, the worker function run in-process, request mapping."""

from __future__ import annotations

import os
import time
from datetime import timedelta
from pathlib import Path

import pytest
from service_helpers import LONG_FIT, upload, wait_for_fit

from app import scratch
from app.db import make_engine, make_sessionmaker
from app.fit_request import fit_options_from_request
from app.startup import clean_up
from app.tables import FitRow, FitRunRow, utcnow
from app.worker import WorkerConfig, execute_fit, pooled_cost_rms_N
from optim.fit import FitOptions
from optim.plots import read_plot_names

QUICK_REQUEST = {"model": "velocity", "compare": [], "cross_validate": False,
                 "pso": {"particles": 10, "iterations": 15, "restarts": 1, "seed": 1}}


def _add_fit(factory, fit_id: str, run_ids: list[str], status: str, **extra) -> None:
    with factory() as session:
        extra.setdefault("cancel_requested", False)
        if status == "running":
            # Claimed by this test (attempt 1, a long lease): the app's reaper leaves it alone.
            extra.setdefault("owner", "test")
            extra.setdefault("attempt", 1)
            extra.setdefault("lease_until", utcnow() + timedelta(hours=1))
        session.add(FitRow(id=fit_id, status=status, request={**QUICK_REQUEST, "run_ids": run_ids},
                           run_ids=run_ids, request_sha256="0" * 64, progress=0.0,
                           created_at=utcnow(), **extra))
        session.flush()
        session.add_all([FitRunRow(fit_id=fit_id, run_id=r) for r in run_ids])
        session.commit()


def _status(factory, fit_id: str) -> FitRow:
    with factory() as session:
        return session.get(FitRow, fit_id)


def _three_runs(client, run_files) -> list[str]:
    return [upload(client, run_files(f"BR10{s:03d}", 10000, s)).json()["id"] for s in (60, 80, 100)]


def _dead_pid() -> int:
    pid = int(Path("/proc/sys/kernel/pid_max").read_text()) - 1
    while Path(f"/proc/{pid}").exists():
        pid -= 1
    return pid


def test_start_up_on_sqlite_requeues_fits_left_running(make_client, run_files, data_dir):
    client = make_client()
    client.portal.call(client.app.state.services.runner.stop)  # this test recovers by hand
    ids = _three_runs(client, run_files)
    factory = client.app.state.services.factory
    # Left running by a server that is gone (its lease not even expired yet).
    _add_fit(factory, "a" * 32, ids, "running", started_at=utcnow())
    host = scratch.tag().split("@")[1]
    fits = data_dir / "fits"
    dead = fits / f"{'a' * 32}.partial-{_dead_pid()}.1@{host}"
    live = fits / f"{'b' * 32}.partial-{scratch.tag()}"  # this process is writing it
    elsewhere = fits / f"{'c' * 32}.partial-{os.getpid()}.1@some_other_host"
    old = fits / f"{'d' * 32}.partial-123"
    for d in (dead, live, elsewhere, old):
        d.mkdir(parents=True)
    two_hours_ago = time.time() - 7200
    os.utime(old, (two_hours_ago, two_hours_ago))
    recovered = clean_up(factory, fits, sole_server=True, max_attempts=3, max_age_s=3600)
    assert (recovered["requeued"], recovered["failed"], recovered["partials"]) == (1, 0, 2)
    row = _status(factory, "a" * 32)
    assert (row.status, row.owner, row.leases_lost, row.error) == ("queued", None, 1, None)
    assert not dead.exists() and not old.exists()
    assert live.exists() and elsewhere.exists()  # a neighbour's may still be written
    assert client.get(f"/fits/{'a' * 32}").json()["status"] == "queued"


def test_start_up_with_other_replicas_possible_touches_no_running_fit(make_client, run_files,
                                                                     data_dir):
    client = make_client()
    client.portal.call(client.app.state.services.runner.stop)
    ids = _three_runs(client, run_files)
    factory = client.app.state.services.factory
    _add_fit(factory, "a" * 32, ids, "running", started_at=utcnow())
    recovered = clean_up(factory, data_dir / "fits", sole_server=False)
    assert recovered["requeued"] == recovered["failed"] == 0
    assert _status(factory, "a" * 32).status == "running"


def test_a_restarted_app_recovers_and_runs_what_was_queued(make_client, run_files,
                                                           database_url, data_dir):
    first = make_client()
    ids = _three_runs(first, run_files)
    make_client.close(first)
    # The server is gone; its rows as a crash left them:
    engine = make_engine(database_url)
    try:
        factory = make_sessionmaker(engine)
        # Its lease expired: on PostgreSQL the new server's reaper takes it up; on SQLite the
        # new server, the only one, would take it up whatever the lease said.
        _add_fit(factory, "b" * 32, ids, "running", started_at=utcnow(),
                 lease_until=utcnow() - timedelta(seconds=1))
        _add_fit(factory, "c" * 32, ids, "queued")
    finally:
        engine.dispose()
    second = make_client(lease_s=2.0, heartbeat_s=0.2)
    assert wait_for_fit(second, "b" * 32)["status"] == "succeeded"
    assert _status(second.app.state.services.factory, "b" * 32).attempt == 2
    assert wait_for_fit(second, "c" * 32)["status"] == "succeeded"
    assert len(second.get("/runs").json()) == 3


def _config(client, data_dir: Path) -> WorkerConfig:
    settings = client.app.state.services.settings
    return WorkerConfig(database_url=settings.resolved_database_url, data_dir=str(data_dir),
                        progress_interval_s=0.0)


def test_execute_fit_in_process_writes_report_and_artifacts(client, run_files, data_dir):
    ids = _three_runs(client, run_files)
    factory = client.app.state.services.factory
    # Claimed by us (status running) so the server's own runner leaves it alone.
    _add_fit(factory, "d" * 32, ids, "running", started_at=utcnow())
    assert execute_fit("d" * 32, 1, _config(client, data_dir)) == "succeeded"
    row = _status(factory, "d" * 32)
    assert row.status == "succeeded" and row.progress == 1.0
    assert row.report["load_cases"][0]["payload_kg"] == 10000
    assert {"report.json", "report.md", "report.html", "runs.csv",
            "plot-data.npz"} <= set(row.artifacts)
    fit_dir = data_dir / "fits" / ("d" * 32)
    # Plots are listed, in both formats, but drawn only when first asked for.
    plots = {name for name in row.artifacts if name.startswith("plots/")}
    drawable = read_plot_names(fit_dir / "plot-data.npz")
    assert plots == {f"plots/{n}.{fmt}" for n in drawable for fmt in ("png", "svg")}
    assert "plots/fit_BR10060.png" in plots and not (fit_dir / "plots").exists()
    for name in set(row.artifacts) - plots:
        assert (fit_dir / name).is_file()
    assert not list((data_dir / "fits").glob("*.partial-*"))
    assert row.progress_detail is not None and row.progress_detail["model"] == "velocity"


def test_execute_fit_honours_a_cancel_request(client, run_files, data_dir):
    ids = _three_runs(client, run_files)
    factory = client.app.state.services.factory
    _add_fit(factory, "e" * 32, ids, "running", started_at=utcnow(), cancel_requested=True,
             cancel_reason="user")
    assert execute_fit("e" * 32, 1, _config(client, data_dir)) == "cancelled"
    assert _status(factory, "e" * 32).status == "cancelled"
    _add_fit(factory, "f" * 32, ids, "running", started_at=utcnow(), cancel_requested=True,
             cancel_reason="shutdown")
    # Its server shuts down: back to the queue, for the next server to run.
    assert execute_fit("f" * 32, 1, _config(client, data_dir)) == "queued"
    row = _status(factory, "f" * 32)
    assert (row.status, row.cancel_requested, row.owner, row.leases_lost) == (
        "queued", False, None, 0)
    assert not (data_dir / "fits" / ("f" * 32)).exists()


def test_execute_fit_records_a_bad_request_as_failed(client, run_files, data_dir):
    ids = _three_runs(client, run_files)
    factory = client.app.state.services.factory
    with factory() as session:
        session.add(FitRow(id="9" * 32, status="running", owner="test", attempt=1,
                           lease_until=utcnow() + timedelta(hours=1),
                           request={**QUICK_REQUEST, "fixed": {"Z9": 1.5}},
                           run_ids=ids, request_sha256="0" * 64, progress=0.0,
                           cancel_requested=False, created_at=utcnow()))
        session.commit()
    assert execute_fit("9" * 32, 1, _config(client, data_dir)) == "failed"
    assert _status(factory, "9" * 32).error.startswith("the fit could not run")


def test_execute_fit_says_which_stored_file_is_gone(client, run_files, data_dir):
    ids = _three_runs(client, run_files)
    run = client.get(f"/runs/{ids[1]}").json()
    sha = run["files"][0]["sha256"]
    (data_dir / "blobs" / sha[:2] / sha).unlink()
    factory = client.app.state.services.factory
    _add_fit(factory, "8" * 32, ids, "running", started_at=utcnow())
    assert execute_fit("8" * 32, 1, _config(client, data_dir)) == "failed"
    error = _status(factory, "8" * 32).error
    assert error.startswith("the fit could not run") and "bug" not in error
    assert ids[1] in error and "missing from" in error and "BR10080.csv" in error


def test_a_fit_the_server_gave_up_on_is_not_overwritten(client, run_files, data_dir):
    ids = _three_runs(client, run_files)
    factory = client.app.state.services.factory
    _add_fit(factory, "7" * 32, ids, "failed")
    assert execute_fit("7" * 32, 1, _config(client, data_dir)) == "failed"
    assert _status(factory, "7" * 32).report is None


def test_request_maps_onto_fit_options():
    options = fit_options_from_request(
        {"model": "lagged", "model_options": {"fz_source": "measured"}, "compare": ["legacy"],
         "pso": {"particles": 20, "iterations": None, "restarts": 2, "seed": 9, "ftol": 0.0},
         "window": {"start_s": 0.0, "stop_s": 9.0}, "bounds": {"A21": [-1, 1]},
         "fixed": {"O_ff": 0}, "weights": {"id1": 2.0}, "single_group": True,
         "cross_validate": False},
        {"id1": "BR10060"}, time_budget_s=30)
    assert options.model == "lagged" and options.compare == ("legacy",)
    assert (options.particles, options.restarts, options.seed, options.ftol) == (20, 2, 9, 0.0)
    assert options.iterations == FitOptions().iterations  # the engine's default: none asked
    assert options.window_s == (0.0, 9.0)
    assert options.bounds == {"A21": (-1.0, 1.0)} and options.fixed == {"O_ff": 0.0}
    assert options.weights == {"BR10060": 2.0}
    assert options.single_group and not options.cross_validate
    assert options.time_budget_s == 30


def test_pooled_cost_weights_load_cases_by_samples():
    report = {"load_cases": [{"cost_rms_N": 3.0, "n_samples": 100},
                             {"cost_rms_N": 4.0, "n_samples": 300}]}
    assert pooled_cost_rms_N(report) == pytest.approx((0.25 * 9 + 0.75 * 16) ** 0.5)
    assert pooled_cost_rms_N({"load_cases": []}) is None


def _wait_running_with_worker(client, fit_id: str) -> dict:
    deadline = time.monotonic() + 120
    while True:
        body = client.get(f"/fits/{fit_id}").json()
        row = _status(client.app.state.services.factory, fit_id)
        if body["status"] == "running" and row.worker_pid and body["progress_detail"]:
            return {**body, "worker_pid": row.worker_pid}
        assert body["status"] in ("queued", "running"), body
        assert time.monotonic() < deadline, body
        time.sleep(0.1)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_graceful_shutdown_gives_a_running_fit_back_to_the_queue(make_client, run_files,
                                                                 database_url):
    client = make_client()
    ids = _three_runs(client, run_files)
    fit_id = client.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
    _wait_running_with_worker(client, fit_id)
    make_client.close(client)  # lifespan shutdown, as on SIGTERM
    engine = make_engine(database_url)
    try:
        row = _status(make_sessionmaker(engine), fit_id)
    finally:
        engine.dispose()
    # Given back, not failed: the next server (or another replica) runs it again.
    assert (row.status, row.owner, row.lease_until, row.attempt, row.leases_lost) == (
        "queued", None, None, 1, 0)
    assert row.progress == 0.0 and row.progress_detail is None and row.error is None


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_worker_that_dies_fails_its_fit_and_the_pool_recovers(client, run_files):
    import os
    import signal

    ids = _three_runs(client, run_files)
    fit_id = client.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
    running = _wait_running_with_worker(client, fit_id)
    os.kill(running["worker_pid"], signal.SIGKILL)  # the worker this test's app started
    body = wait_for_fit(client, fit_id)
    assert body["status"] == "failed" and "worker process died" in body["error"]
    quick = client.post("/fits", json={"run_ids": ids, **QUICK_REQUEST}).json()["id"]
    assert wait_for_fit(client, quick)["status"] == "succeeded"
    assert client.get("/health").json()["workers"]["pool"] == "ok"
