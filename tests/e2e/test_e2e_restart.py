"""Crash recovery: SIGKILL the server in the middle of a long fit, start it again: the only
server of its SQLite database, it queues the fit again and finishes it."""

from __future__ import annotations

import time

import pytest
from live_server import alive
from service_helpers import LONG_FIT, upload, wait_for_fit, write_synthetic
from sqlalchemy import create_engine, text

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

QUICK = {"pso": {"particles": 12, "iterations": 30, "restarts": 1}, "cross_validate": False,
         "compare": []}


def test_sigkill_during_a_fit_then_restart(start_server, tmp_path):
    # The fit stops itself after its budget, so that its second attempt ends on its own.
    server = start_server(HITCHFIT_FIT_TIME_BUDGET_S="15")
    with server.client() as http:
        ids = []
        for speed in (60, 80, 100):
            paths = write_synthetic(tmp_path / "runs", f"BR10{speed:03d}", 10000, speed)
            ids.append(upload(http, [(p.name, p.read_bytes()) for p in paths]).json()["id"])
        fit_id = http.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
        running = wait_for_fit(http, fit_id, statuses=("running",), timeout_s=120)
        deadline = time.monotonic() + 60
        while running["progress_detail"] is None and time.monotonic() < deadline:
            time.sleep(0.1)
            running = http.get(f"/fits/{fit_id}").json()
        assert running["progress_detail"] is not None

    orphans = server.kill()
    assert orphans, "the fit should have been running in a worker process"
    # The workers notice their server is gone and stop, instead of fitting on for nobody.
    deadline = time.monotonic() + 30
    while any(alive(p) for p in orphans) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not [p for p in orphans if alive(p)]

    again = start_server(data_dir=server.data_dir, HITCHFIT_FIT_TIME_BUDGET_S="15")
    with again.client() as http:
        assert sorted(r["id"] for r in http.get("/runs").json()) == sorted(ids)
        # Queued again at start-up (nothing else can hold a SQLite database), and finished.
        old = wait_for_fit(http, fit_id, timeout_s=300)
        assert old["status"] == "succeeded", old["error"]
        assert old["finished_at"] is not None
        assert http.get(f"/fits/{fit_id}/report", params={"format": "md"}).status_code == 200
        new = http.post("/fits", json={"run_ids": ids, **QUICK})
        assert new.status_code == 202
        done = wait_for_fit(http, new.json()["id"], timeout_s=300)
        assert done["status"] == "succeeded", done["error"]
        assert http.get("/health").json()["workers"]["running"] == 0
    engine = create_engine(f"sqlite:///{server.data_dir / 'hitchfit.db'}")
    try:
        with engine.connect() as conn:
            attempt, lost = conn.execute(text("SELECT attempt, leases_lost FROM fits WHERE id = :i"),
                                         {"i": fit_id}).one()
    finally:
        engine.dispose()
    assert (attempt, lost) == (2, 1)
