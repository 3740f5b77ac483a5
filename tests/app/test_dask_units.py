"""The unit rows of a fit spread over a cluster (app.fit_store): fencing by the fit's claim and
the unit's attempt, progress and lease from the units, one assembler, finished units kept
across claims. Plain database tests (SQLite and PostgreSQL); no cluster needed."""

from __future__ import annotations

from app import fit_store


def _running_fit(factory, n_units: int = 2):
    fit = fit_store.create(factory, request={}, options={}, run_ids=["r1"], digest="d")
    (claim,) = fit_store.claim(factory, "replica-a", lease_s=30)
    assert fit_store.plan_units(factory, fit.id, claim.attempt, [(3.0, None)] * n_units) == \
        list(range(n_units))
    return fit.id, claim


def _doc(i: int) -> dict:
    return {"index": i, "note": None}


def test_units_are_fenced_and_the_last_one_stored_gets_every_result(factory):
    fit_id, claim = _running_fit(factory)
    a = fit_store.start_unit(factory, fit_id, claim.attempt, 0, worker="w1", lease_s=30)
    b = fit_store.start_unit(factory, fit_id, claim.attempt, 1, worker="w2", lease_s=30)
    assert (a.token, b.token, a.done) == (1, 1, False)
    # The scheduler re-runs unit 0 (its worker died): the first execution's writes count no more.
    again = fit_store.start_unit(factory, fit_id, claim.attempt, 0, worker="w2", lease_s=30)
    assert again.token == 2
    stale = fit_store.record_unit_progress(factory, fit_id, claim.attempt, 0, a.token,
                                           fraction=0.5, best_cost_rms_N=1.0, detail={},
                                           lease_s=30)
    assert not stale.running
    assert fit_store.finish_unit(factory, fit_id, claim.attempt, 0, a.token, _doc(0)) is None

    p = fit_store.record_unit_progress(factory, fit_id, claim.attempt, 0, again.token,
                                       fraction=0.5, best_cost_rms_N=1.0, detail={}, lease_s=30)
    assert p.running and not p.cancel_requested
    with factory() as s:
        assert fit_store.get(s, fit_id).progress == 0.25  # (0.5 + 0) / 2, equal weights
    # Progress never goes down, whatever a unit reports.
    fit_store.record_unit_progress(factory, fit_id, claim.attempt, 0, again.token, fraction=0.1,
                                   best_cost_rms_N=1.0, detail={}, lease_s=30)
    with factory() as s:
        assert fit_store.get(s, fit_id).progress == 0.25

    assert fit_store.finish_unit(factory, fit_id, claim.attempt, 0, again.token, _doc(0)) == []
    assert fit_store.finish_unit(factory, fit_id, claim.attempt, 1, b.token, _doc(1)) == \
        [_doc(0), _doc(1)]
    # A unit of another claim of the fit is not there to run.
    assert fit_store.start_unit(factory, fit_id, claim.attempt + 1, 0, worker="w", lease_s=30) \
        is None


def test_a_fit_taken_up_again_runs_only_the_units_not_done(factory):
    fit_id, claim = _running_fit(factory, n_units=3)
    u = fit_store.start_unit(factory, fit_id, claim.attempt, 1, worker="w1", lease_s=30)
    fit_store.finish_unit(factory, fit_id, claim.attempt, 1, u.token, _doc(1))
    assert fit_store.release(factory, fit_id, claim.attempt)
    (again,) = fit_store.claim(factory, "replica-b", lease_s=30)
    assert fit_store.plan_units(factory, fit_id, again.attempt, [(3.0, None)] * 3) == [0, 2]
    # The stale claim's executions write nothing.
    assert fit_store.start_unit(factory, fit_id, claim.attempt, 0, worker="w", lease_s=30) is None
    for i in (0, 2):
        s = fit_store.start_unit(factory, fit_id, again.attempt, i, worker="w", lease_s=30)
        out = fit_store.finish_unit(factory, fit_id, again.attempt, i, s.token, _doc(i))
    assert out == [_doc(0), _doc(1), _doc(2)]
    # Another plan (other weights: the fit's runs or options changed) keeps nothing.
    assert fit_store.release(factory, fit_id, again.attempt)
    (third,) = fit_store.claim(factory, "replica-c", lease_s=30)
    assert fit_store.plan_units(factory, fit_id, third.attempt, [(5.0, None)] * 3) == [0, 1, 2]


def test_every_unit_done_but_no_report_one_unit_assembles(factory):
    fit_id, claim = _running_fit(factory, n_units=1)
    u = fit_store.start_unit(factory, fit_id, claim.attempt, 0, worker="w1", lease_s=30)
    fit_store.finish_unit(factory, fit_id, claim.attempt, 0, u.token, _doc(0))
    # Its worker died assembling: the unit started again finds its result stored.
    rerun = fit_store.start_unit(factory, fit_id, claim.attempt, 0, worker="w2", lease_s=30)
    assert rerun.done
    assert fit_store.unit_results(factory, fit_id, claim.attempt) == [_doc(0)]
    assert fit_store.release(factory, fit_id, claim.attempt)
    (again,) = fit_store.claim(factory, "replica-b", lease_s=30)
    assert fit_store.plan_units(factory, fit_id, again.attempt, [(3.0, None)]) == [0]


def test_a_cancel_reaches_the_units(factory):
    fit_id, claim = _running_fit(factory)
    u = fit_store.start_unit(factory, fit_id, claim.attempt, 0, worker="w1", lease_s=30)
    fit_store.cancel(factory, fit_id)
    p = fit_store.record_unit_progress(factory, fit_id, claim.attempt, 0, u.token, fraction=0.2,
                                       best_cost_rms_N=None, detail={}, lease_s=30)
    assert p.running and p.cancel_requested and p.cancel_reason == "user"


def test_a_unit_s_heartbeat_renews_its_fit_s_lease_only_under_its_own_attempt(factory):
    fit_id, claim = _running_fit(factory)
    with factory() as s:
        before = fit_store.get(s, fit_id).lease_until
    u = fit_store.start_unit(factory, fit_id, claim.attempt, 0, worker="w1", lease_s=600)
    with factory() as s:
        renewed = fit_store.get(s, fit_id).lease_until
    assert renewed > before
    assert fit_store.renew_unit(factory, fit_id, claim.attempt, 0, u.token, lease_s=900)
    assert not fit_store.renew_unit(factory, fit_id, claim.attempt, 0, u.token + 1, lease_s=900)
    assert fit_store.release(factory, fit_id, claim.attempt)
    assert not fit_store.renew_unit(factory, fit_id, claim.attempt, 0, u.token, lease_s=900)
