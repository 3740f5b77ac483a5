"""Waveform metrics against values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from optim import metrics

MODEL = np.array([1.0, -2.0, 3.0, -4.0])
REF = np.array([2.0, -2.0, 2.0, -2.0])
# By hand: RMS(model) = sqrt((1+4+9+16)/4) = sqrt(7.5); RMS(ref) = 2.
# residual = [-1, 0, 1, -2]: RMSE = sqrt(6/4) = sqrt(1.5); max |e| = 2.
# ref mean 0, SS_tot = 16, SS_res = 6 -> R^2 = 1 - 6/16 = 0.625.


def test_rms():
    assert metrics.rms(MODEL) == pytest.approx(math.sqrt(7.5), rel=1e-15)
    assert metrics.rms(REF) == 2.0


def test_rms_error_pct_is_the_thesis_metric_with_the_model_rms_below():
    expected = abs(math.sqrt(7.5) - 2.0) / math.sqrt(7.5) * 100.0
    assert metrics.rms_error_pct(MODEL, REF) == pytest.approx(expected, rel=1e-14)
    # Table 3, 20 t at 60 km/h: model 4.306e4, TruckSim 4.123e4 -> 4.25 % (printed 4.245).
    m = np.full(5, 4.306e4)
    r = np.full(5, 4.123e4)
    assert metrics.rms_error_pct(m, r) == pytest.approx(4.2499, abs=1e-3)


def test_rms_error_pct_ignores_shape():
    """Same RMS, opposite shape: the thesis metric scores 0 %, the waveform metrics do not."""
    ref = np.array([1.0, -1.0, 1.0, -1.0])
    model = -ref
    assert metrics.rms_error_pct(model, ref) == 0.0
    assert metrics.nrmse_pct(model, ref) == pytest.approx(200.0)
    assert metrics.r2(model, ref) == pytest.approx(-3.0)


def test_rmse_nrmse_r2_max():
    assert metrics.rmse(MODEL, REF) == pytest.approx(math.sqrt(1.5), rel=1e-15)
    assert metrics.nrmse_pct(MODEL, REF) == pytest.approx(math.sqrt(1.5) / 2.0 * 100.0, rel=1e-14)
    assert metrics.r2(MODEL, REF) == pytest.approx(0.625, rel=1e-15)
    assert metrics.max_abs_error(MODEL, REF) == 2.0


def test_r2_about_the_reference_mean():
    ref = np.array([10.0, 12.0, 14.0])
    model = np.array([11.0, 12.0, 13.0])
    # SS_tot = 4 + 0 + 4 = 8, SS_res = 1 + 0 + 1 = 2.
    assert metrics.r2(model, ref) == pytest.approx(0.75)


def test_degenerate_inputs():
    zero = np.zeros(3)
    assert math.isnan(metrics.rms_error_pct(zero, np.ones(3)))
    assert math.isnan(metrics.nrmse_pct(np.ones(3), zero))
    assert math.isnan(metrics.r2(np.ones(3), np.full(3, 5.0)))
    with pytest.raises(ValueError, match="equal length"):
        metrics.rmse(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="non-empty"):
        metrics.rmse(np.ones(0), np.ones(0))


def test_per_run_metrics_collects_everything():
    m = metrics.per_run_metrics("BR10060", 60.0, MODEL, REF, weight=2.0)
    assert m.name == "BR10060" and m.speed_kmh == 60.0 and m.n_samples == 4 and m.weight == 2.0
    assert m.rms_model_N == pytest.approx(math.sqrt(7.5))
    assert m.rms_reference_N == 2.0
    assert m.rmse_N == pytest.approx(math.sqrt(1.5))
    assert m.r2 == pytest.approx(0.625)
    assert m.max_abs_error_N == 2.0
    assert set(m.to_dict()) >= {"name", "speed_kmh", "rms_model_N", "rms_reference_N",
                                "rms_error_pct", "rmse_N", "nrmse_pct", "r2", "max_abs_error_N"}
