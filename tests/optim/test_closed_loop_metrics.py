"""Closed-loop metrics per run: scores of the loop against the record."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.closed_loop import prepare_loop, replay_measured, simulate_loop
from model.hitch import get_model
from model.reference import simulate_braking
from model.run import build_run
from optim.closed_loop_metrics import closed_loop_metrics, stop_distance_m


@pytest.fixture(scope="module")
def runs():
    return [build_run(r) for r in simulate_braking([(20000.0, 60.0), (20000.0, 100.0)])]


def test_stop_distance_interpolates_the_zero_crossing():
    t = np.arange(6.0)
    v = np.array([2.0, 2.0, 2.0, 1.0, -1.0, 0.0])
    x = np.array([0.0, 2.0, 4.0, 5.5, 5.5, 5.5])
    # onset at t = 1 (x = 2); crossing half-way between samples 3 and 4
    assert stop_distance_m(t, v, x, 1.0) == pytest.approx(5.5 - 2.0)
    assert math.isnan(stop_distance_m(t, np.ones(6), x, 1.0))


def test_measured_force_scores_nearly_perfectly(runs):
    res = replay_measured(runs)
    scores = closed_loop_metrics(res, [r.brake_onset_s for r in runs])
    for s in scores[0]:
        assert s["stable"] and s["fx_nrmse_pct"] == 0.0
        assert s["speed_rmse_mps"] < 0.1
        assert abs(s["stop_distance_error_m"]) < 0.06


def test_model_scores_rank_a_spoilt_coefficient_set_lower_and_unstable_is_none(runs):
    model = get_model("velocity")
    X = np.concatenate([model.design(r) for r in runs])
    y = np.concatenate([r.hitch_fx_N for r in runs])
    scale = np.sqrt(np.mean(X**2, axis=0))
    good = np.linalg.lstsq(X / scale, y, rcond=None)[0] / scale
    spoilt = good.copy()
    # 20 kN more pull back on the tractor: it stops short (a push would carry it past the
    # record's stop, where the recorded tyre forces fall away, and it might never stop)
    spoilt[list(model.param_names).index("O_ff")] -= 2e4
    unstable = good.copy()
    unstable[list(model.param_names).index("A23")] = -2e6
    res = simulate_loop(prepare_loop(runs, model), model, np.stack([good, spoilt, unstable]))
    scores = closed_loop_metrics(res, [r.brake_onset_s for r in runs])
    for i in range(len(runs)):
        g, s, u = scores[0][i], scores[1][i], scores[2][i]
        assert g["stable"] and s["stable"]
        assert g["fx_nrmse_pct"] < s["fx_nrmse_pct"]
        assert abs(g["stop_distance_error_m"]) < abs(s["stop_distance_error_m"])
        assert u == {"fx_nrmse_pct": None, "speed_rmse_mps": None, "stop_distance_error_m": None,
                     "stable": False}


def test_onsets_must_match_the_runs(runs):
    with pytest.raises(ValueError, match="onsets"):
        closed_loop_metrics(replay_measured(runs), [1.0])
