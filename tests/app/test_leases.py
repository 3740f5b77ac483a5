"""Leases on the job table (app.fit_store): claims, heartbeats, reaping and fencing tokens, on
SQLite and PostgreSQL; and the refusal of a second server on one SQLite database."""

from __future__ import annotations

import threading
from datetime import timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, text, update

from app import fit_store
from app.db import make_engine, make_sessionmaker
from app.errors import StartupRefused
from app.fit_store import ClaimedFit
from app.main import create_app
from app.settings import Settings
from app.startup import hold_sqlite
from app.tables import FitRow, utcnow
from optim.options import FitOptions


def _create(factory) -> str:
    return fit_store.create(factory, request={"run_ids": ["r1"]},
                            options=FitOptions(compare=()).to_dict(), run_ids=["r1"],
                            digest="d" * 64).id


def _row(factory, fit_id: str) -> FitRow:
    with factory() as session:
        return fit_store.get(session, fit_id)


def _expire(factory, fit_id: str) -> None:
    """Let the fit's lease run out, as when its owner stops renewing it."""
    with factory() as session:
        session.execute(update(FitRow).where(FitRow.id == fit_id)
                        .values(lease_until=utcnow() - timedelta(seconds=5)))
        session.commit()


def test_a_claim_records_owner_attempt_and_a_lease_on_the_database_clock(factory):
    fit_id = _create(factory)
    claimed = fit_store.claim(factory, "replica-a", lease_s=30)
    assert claimed == [ClaimedFit(fit_id, 1)]
    with factory() as session:
        postgres = session.get_bind().dialect.name == "postgresql"
        db_now = session.scalar(text("SELECT now()")) if postgres else utcnow()
    row = _row(factory, fit_id)
    assert (row.status, row.owner, row.attempt, row.leases_lost) == ("running", "replica-a", 1, 0)
    assert 25 < (row.lease_until - db_now).total_seconds() <= 30
    # Renewing: only the owner's claim, and only under its attempt.
    assert fit_store.renew(factory, "replica-b", claimed, lease_s=300) == set()
    assert fit_store.renew(factory, "replica-a", [ClaimedFit(fit_id, 7)], lease_s=300) == set()
    assert _row(factory, fit_id).lease_until == row.lease_until
    assert fit_store.renew(factory, "replica-a", claimed, lease_s=300) == set(claimed)
    assert (_row(factory, fit_id).lease_until - utcnow()).total_seconds() > 250
    assert fit_store.reap(factory, max_attempts=3) == {"cancelled": [], "failed": [],
                                                       "requeued": []}  # not expired


def test_a_late_write_with_a_stale_token_changes_nothing(factory):
    fit_id = _create(factory)
    stale = fit_store.claim_next(factory, "replica-a", lease_s=30)
    assert fit_store.start(factory, fit_id, stale.attempt, worker_pid=111).status == "running"
    _expire(factory, fit_id)  # replica-a presumed dead ...
    assert fit_store.reap(factory, max_attempts=3)["requeued"] == [fit_id]
    fresh = fit_store.claim_next(factory, "replica-b", lease_s=30)  # ... its fit taken up
    assert fresh == ClaimedFit(fit_id, 2)
    assert fit_store.start(factory, fit_id, 2, worker_pid=222).status == "running"
    fit_store.record_progress(factory, fit_id, 2, fraction=0.25, best_cost_rms_N=5.0,
                              detail={"by": "fresh"})
    before = _row(factory, fit_id)

    # replica-a's execution was alive after all: every write it tries is refused.
    assert fit_store.start(factory, fit_id, 1, worker_pid=111).status == "stale"
    late = fit_store.record_progress(factory, fit_id, 1, fraction=0.9, best_cost_rms_N=1.0,
                                     detail={"by": "stale"})
    assert not late.running
    published = []
    assert not fit_store.finish_succeeded(factory, fit_id, 1, report={"stale": True},
                                          artifacts=["report.json"], best_cost_rms_N=1.0,
                                          publish=lambda: published.append("stale"))
    assert published == []  # its files are never put in place
    assert fit_store.finish_failed(factory, stale, "stale failure") == 0
    assert not fit_store.finish_cancelled(factory, fit_id, 1)
    assert not fit_store.release(factory, fit_id, 1)
    assert fit_store.renew(factory, "replica-a", [stale], lease_s=30) == set()
    after = _row(factory, fit_id)
    for column in ("status", "owner", "attempt", "progress", "progress_detail", "worker_pid",
                   "error", "report", "lease_until"):
        assert getattr(after, column) == getattr(before, column), column

    # The holder's outcome is recorded, its files published under the claim.
    assert fit_store.finish_succeeded(factory, fit_id, 2, report={"ok": True},
                                      artifacts=["report.json"], best_cost_rms_N=4.0,
                                      publish=lambda: published.append("fresh"))
    assert published == ["fresh"]
    done = _row(factory, fit_id)
    assert (done.status, done.report, done.owner, done.lease_until) == (
        "succeeded", {"ok": True}, None, None)


def test_a_publish_that_fails_leaves_the_fit_running(factory):
    fit_id = _create(factory)
    claimed = fit_store.claim_next(factory, "replica-a", lease_s=30)

    def publish():
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        fit_store.finish_succeeded(factory, fit_id, claimed.attempt, report={}, artifacts=[],
                                   best_cost_rms_N=None, publish=publish)
    row = _row(factory, fit_id)
    assert (row.status, row.report) == ("running", None)


def test_the_reaper_requeues_until_the_attempt_limit_then_fails_saying_why(factory):
    fit_id = _create(factory)
    for attempt in (1, 2):
        assert fit_store.claim_next(factory, f"replica-{attempt}", lease_s=30).attempt == attempt
        _expire(factory, fit_id)
        reaped = fit_store.reap(factory, max_attempts=2)
        assert reaped == ({"cancelled": [], "failed": [], "requeued": [fit_id]} if attempt == 1
                          else {"cancelled": [], "failed": [fit_id], "requeued": []})
        assert fit_store.reap(factory, max_attempts=2)["requeued"] == []  # once only
    row = _row(factory, fit_id)
    assert (row.status, row.leases_lost, row.owner, row.lease_until) == ("failed", 2, None, None)
    assert row.finished_at is not None
    assert row.error == fit_store.LOST.format(n=2)
    assert "started 2 time(s)" in row.error and "server running it was lost" in row.error
    assert fit_store.claim_next(factory, "replica-3", lease_s=30) is None


def test_the_reaper_cancels_a_fit_whose_user_cancelled_it_on_a_dead_owner(factory):
    fit_id = _create(factory)
    fit_store.claim_next(factory, "replica-a", lease_s=30)
    assert fit_store.cancel(factory, fit_id)[1] == "cancelling"
    _expire(factory, fit_id)
    assert fit_store.reap(factory, max_attempts=3)["cancelled"] == [fit_id]
    assert _row(factory, fit_id).status == "cancelled"


def test_a_shutdown_request_does_not_override_a_user_cancel(factory):
    fit_id = _create(factory)
    claimed = fit_store.claim_next(factory, "replica-a", lease_s=30)
    fit_store.cancel(factory, fit_id)
    fit_store.request_shutdown(factory, [claimed])
    assert _row(factory, fit_id).cancel_reason == "user"


def test_racing_dispatchers_never_claim_one_fit_twice(database_url, factory):
    ids = {_create(factory) for _ in range(40)}
    claims: dict[str, list[ClaimedFit]] = {}
    barrier = threading.Barrier(4)

    def dispatcher(name: str) -> None:
        engine = make_engine(database_url)
        mine = claims.setdefault(name, [])
        try:
            own = make_sessionmaker(engine)
            barrier.wait()
            while True:
                got = fit_store.claim(own, name, lease_s=30, limit=3)
                if not got:
                    return
                mine.extend(got)
        finally:
            engine.dispose()

    threads = [threading.Thread(target=dispatcher, args=(f"replica-{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    claimed = [c.id for got in claims.values() for c in got]
    assert sorted(claimed) == sorted(ids)  # each fit exactly once
    with factory() as session:
        rows = {r.id: r for r in session.scalars(select(FitRow))}
    for name, got in claims.items():
        for c in got:
            assert (rows[c.id].owner, rows[c.id].attempt, rows[c.id].status) == (
                name, 1, "running")


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_second_server_on_one_sqlite_database_is_refused(database_url, data_dir):
    first = hold_sqlite(database_url)
    try:
        with pytest.raises(StartupRefused, match="SQLite serves one server process") as info:
            hold_sqlite(database_url)
        assert "PostgreSQL" in str(info.value) and "hitchfit.db" in str(info.value)
        app = create_app(Settings(data_dir=data_dir, database_url=database_url,
                                  warm_workers=False, workers=1))
        with pytest.raises(StartupRefused, match="another hitchfit server"), TestClient(app):
            pass
    finally:
        first.close()
    # Its holder gone, the database is free again.
    hold_sqlite(database_url).close()
    assert hold_sqlite("postgresql+psycopg://u@h/db") is None


def test_lease_settings_defaults_and_a_heartbeat_longer_than_the_lease_refused():
    settings = Settings()
    assert (settings.lease_s, settings.heartbeat_s, settings.max_attempts,
            settings.abandoned_after_s) == (30.0, 5.0, 3, 3600.0)
    with pytest.raises(ValueError, match="must be less than HITCHFIT_LEASE_S") as info:
        Settings(lease_s=2, heartbeat_s=2)
    assert info.value.errors()[0]["loc"] == ("heartbeat_s",)
