"""app.fit_store: each transition of a fit row, guarded against the races it can lose; on SQLite
and PostgreSQL."""

from __future__ import annotations

import pytest

from app import fit_store
from app.errors import Conflict, IdempotencyKeyReused, NotFound
from app.tables import FitRow
from optim.options import FitOptions

OWNER = "test-replica"




def _create(factory, key=None, digest="d" * 64) -> FitRow:
    return fit_store.create(factory, request={"run_ids": ["r1"]},
                            options=FitOptions(compare=()).to_dict(), run_ids=["r1"],
                            digest=digest, idempotency_key=key)


def _row(factory, fit_id) -> FitRow:
    with factory() as session:
        return fit_store.get(session, fit_id)


def test_a_fit_from_queued_to_succeeded(factory):
    row = _create(factory)
    assert row.status == "queued" and fit_store.count_queued(factory) == 1
    claimed = fit_store.claim_next(factory, OWNER, lease_s=60)
    assert claimed.id == row.id and fit_store.claim_next(factory, OWNER, lease_s=60) is None
    job = fit_store.start(factory, row.id, 1, worker_pid=4242)
    assert job.status == "running" and list(job.runs) == ["r1"] and job.runs["r1"].files == []
    assert FitOptions.from_dict(job.options) == FitOptions(compare=())
    state = fit_store.record_progress(factory, row.id, 1, fraction=0.5, best_cost_rms_N=12.0,
                                      detail={"stage": "fit"})
    assert state == fit_store.Progress(running=True, cancel_requested=False, cancel_reason=None)
    assert fit_store.finish_succeeded(factory, row.id, 1, report={"load_cases": []},
                                      artifacts=["report.json"], best_cost_rms_N=11.0)
    done = _row(factory, row.id)
    assert (done.status, done.progress, done.worker_pid, done.artifacts) == (
        "succeeded", 1.0, 4242, ["report.json"])
    # Finished: the worker's later writes find nothing to change.
    assert not fit_store.finish_succeeded(factory, row.id, 1, report={}, artifacts=[],
                                          best_cost_rms_N=None)
    assert fit_store.finish_failed(factory, claimed, "late") == 0
    assert not fit_store.record_progress(factory, row.id, 1, fraction=0.9, best_cost_rms_N=None,
                                         detail={}).running
    with pytest.raises(Conflict, match="already succeeded") as info:
        fit_store.cancel(factory, row.id)
    assert info.value.details == {"fit_status": "succeeded"}


def test_cancel_a_queued_and_a_running_fit(factory):
    queued = _create(factory)
    row, outcome = fit_store.cancel(factory, queued.id)
    assert (row.status, outcome) == ("cancelled", "cancelled")
    assert fit_store.claim_next(factory, OWNER, lease_s=60) is None
    assert fit_store.cancel(factory, queued.id)[1] == "cancelled"  # again: the same answer

    running = _create(factory)
    assert fit_store.claim_next(factory, OWNER, lease_s=60).id == running.id
    row, outcome = fit_store.cancel(factory, running.id)
    assert (row.status, outcome, row.cancel_requested) == ("running", "cancelling", True)
    state = fit_store.record_progress(factory, running.id, 1, fraction=0.1, best_cost_rms_N=None,
                                      detail={})
    assert state.cancel_requested and state.cancel_reason == "user"
    assert fit_store.finish_cancelled(factory, running.id, 1)
    assert _row(factory, running.id).status == "cancelled"
    with pytest.raises(NotFound, match="no fit nope"):
        fit_store.cancel(factory, "nope")


def test_unclaim_shutdown_release_and_start_up_recovery(factory):
    a, b, c = _create(factory), _create(factory), _create(factory)
    first = fit_store.claim_next(factory, OWNER, lease_s=60)
    assert (first.id, first.attempt) == (a.id, 1)  # oldest first
    assert fit_store.unclaim(factory, first)
    assert _row(factory, a.id).status == "queued" and _row(factory, a.id).started_at is None
    again = fit_store.claim_next(factory, OWNER, lease_s=60)
    assert (again.id, again.attempt) == (a.id, 2)  # every claim is a new fencing token
    assert fit_store.claim_next(factory, OWNER, lease_s=60) == fit_store.ClaimedFit(b.id, 1)
    fit_store.request_shutdown(factory, [again])
    assert fit_store.record_progress(factory, a.id, 2, fraction=0.0, best_cost_rms_N=None,
                                     detail={}).cancel_reason == "shutdown"
    assert fit_store.release(factory, a.id, 2)  # a graceful stop gives it back, no loss counted
    row = _row(factory, a.id)
    assert (row.status, row.owner, row.cancel_requested, row.leases_lost) == (
        "queued", None, False, 0)
    with factory() as session:  # a cancel asked of a queued fit that a crash left unrecorded
        session.get(FitRow, c.id).cancel_requested = True
        session.commit()
    # Another replica may be running b: a start-up that cannot know leaves it alone.
    assert fit_store.recover_at_start_up(factory, sole_server=False, max_attempts=3) == {
        "requeued": [], "failed": [], "cancelled": [c.id]}
    assert _row(factory, b.id).status == "running"
    # The only server of its database owned every running fit: b goes back to the queue.
    assert fit_store.recover_at_start_up(factory, sole_server=True, max_attempts=3)[
        "requeued"] == [b.id]
    row = _row(factory, b.id)
    assert (row.status, row.leases_lost, row.attempt, row.lease_until) == ("queued", 1, 1, None)
    assert fit_store.start(factory, b.id, 1, worker_pid=1).status == "queued"  # not the worker's
    assert fit_store.start(factory, "missing", 1, worker_pid=1) is None


def test_idempotency_and_a_run_deleted_meanwhile(factory):
    first = _create(factory, key="k")
    with factory() as session:
        existing = fit_store.find_by_idempotency_key(session, "k")
    assert fit_store.replay(existing, "d" * 64, "k").id == first.id
    with pytest.raises(IdempotencyKeyReused, match="'k' was used for another request"):
        fit_store.replay(existing, "e" * 64, "k")
    # The same key racing in: the store answers with the first fit, or refuses another body.
    assert _create(factory, key="k").id == first.id
    with pytest.raises(IdempotencyKeyReused):
        _create(factory, key="k", digest="e" * 64)
    with pytest.raises(Conflict, match="deleted while the fit was being created"):
        fit_store.create(factory, request={}, options={}, run_ids=["gone"], digest="f" * 64)
    with factory() as session:
        assert [r.id for r in fit_store.list_fits(session)] == [first.id]
        assert fit_store.active_fits_of_run(session, "r1") == [(first.id, "queued")]
