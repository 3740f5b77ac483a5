"""Load-transfer analysis: known answers from synthesised braking runs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from model.errors import RunFormatError
from model.run import run_from_arrays
from model.units import G0
from model.vehicle import DEFAULT_TRAILER_TARE_KG, VehicleParams
from optim.analysis import analyze_run, analyze_runs
from optim.analysis_report import render_analysis_markdown, write_analysis

VEHICLE = VehicleParams()
PER_G = (VEHICLE.H2_m - VEHICLE.H1_m) * VEHICLE.K2 / VEHICLE.trailer_wheelbase_m * G0
"""dW_T2 per kg of semitrailer per g of deceleration."""


def braking_channels(payload_kg, speed_kmh, *, decel_g=0.5, trailer_ratio=1.0, fx_per_kmh=300.0,
                     fx_static_share=0.2, dt=0.05, duration_s=10.0):
    """A stop from ``speed_kmh``: deceleration ramps to ``decel_g`` over 0.5 s from t = 1 s.

    Fz_H and Fz_A3 follow the load-transfer equations with the tractor's deceleration; Ax_2 is
    ``trailer_ratio`` times Ax; |F_xh| = share of m2 a + ``fx_per_kmh`` x initial speed.
    """
    t = np.arange(0.0, duration_s + dt / 2, dt)
    ramp = np.clip((t - 1.0) / 0.5, 0.0, 1.0)
    decel = decel_g * ramp
    v = np.maximum(speed_kmh / 3.6 - np.concatenate([[0.0], np.cumsum(decel[:-1])]) * G0 * dt, 0.0)
    moving = v > 0
    decel = np.where(moving, decel, 0.0)
    m2 = DEFAULT_TRAILER_TARE_KG + payload_kg
    dw = -m2 * PER_G * decel
    w = m2 * G0 / VEHICLE.trailer_wheelbase_m
    return t, {
        "Vx": v * 3.6,
        "Ax": -decel,
        "Ax_2": -decel * trailer_ratio,
        "Fx_H": -(fx_static_share * m2 * decel * G0 + fx_per_kmh * speed_kmh * ramp * moving),
        "Fz_H": w * VEHICLE.B2_m - dw,
        "Fz_A3": w * VEHICLE.C2_m + dw,
        "Pbk_Con": 8.0 * ramp * moving,
    }


def braking_run(name, payload_kg, speed_kmh, *, drop=(), rename=None, **kw):
    t, ch = braking_channels(payload_kg, speed_kmh, **kw)
    for k in drop:
        ch.pop(k)
    for old, new in (rename or {}).items():
        ch[new] = ch.pop(old)
    return run_from_arrays(name, t, ch)


def nine_runs(**kw):
    return [braking_run(f"BR{p:02d}{s:03d}", p * 1000, s, **kw)
            for p in (10, 20, 30) for s in (60, 80, 100)]


def test_load_transfer_follows_eq1_from_the_trailer_acceleration():
    run = braking_run("BR20080", 20000, 80, trailer_ratio=1.1)
    lt = analyze_run(run)
    m2 = DEFAULT_TRAILER_TARE_KG + 20000
    assert lt.semitrailer_mass_kg == m2
    assert lt.accel_source == "Ax_2"
    np.testing.assert_allclose(lt.load_transfer_N, m2 * PER_G * run.raw.data[:, 2])
    assert lt.peak_abs_load_transfer_N == pytest.approx(m2 * PER_G * 0.5 * 1.1, rel=1e-12)
    # Static loads: Table 1 geometry, and vertical equilibrium at every sample.
    assert lt.static_hitch_fz_N == pytest.approx(m2 * G0 * VEHICLE.B2_m / VEHICLE.trailer_wheelbase_m)
    np.testing.assert_allclose(lt.hitch_fz_model_N + lt.axle_load_model_N, m2 * G0)
    # The measured F_zh was made with the tractor's deceleration, a_x2 is 10 % larger.
    assert lt.implied_k2(VEHICLE) == pytest.approx(VEHICLE.K2 / 1.1, rel=1e-9)
    s = lt.summary(VEHICLE)
    assert s["hitch_fz_model_N"]["max"] > s["hitch_fz_measured_N"]["max"] > s["static_hitch_fz_N"]
    assert s["axle_load_model_N"]["min"] < s["axle_load_measured_N"]["min"] < s["static_axle_load_N"]
    assert s["axle_load_channel"] == "Fz_A3"
    assert s["warnings"] == []


def test_rms_of_fx_over_the_nine_seconds_after_brake_onset():
    run = braking_run("BR20080", 20000, 80, duration_s=14.0)
    lt = analyze_run(run)
    t = run.time_s - run.brake_onset_s
    inside = (t >= -1e-9) & (t <= 9.0 + 1e-9)
    assert inside.sum() < run.n_samples  # the window matters
    assert lt.rms_hitch_fx_N == pytest.approx(float(np.sqrt(np.mean(run.hitch_fx_N[inside] ** 2))))
    assert lt.summary()["rms_hitch_fx_N"] == lt.rms_hitch_fx_N


def test_measured_and_equation_agree_when_the_file_follows_the_equations():
    lt = analyze_run(braking_run("BR30100", 30000, 100))
    s = lt.summary(VEHICLE)
    assert s["hitch_fz_model_vs_measured"]["max_abs_diff_N"] < 1e-6
    assert s["axle_load_model_vs_measured"]["max_abs_diff_N"] < 1e-6
    assert s["implied_K2"] == pytest.approx(VEHICLE.K2, rel=1e-9)


def test_tractor_acceleration_stands_in_without_ax2():
    run = braking_run("BR10060", 10000, 60, drop=("Ax_2",))
    lt = analyze_run(run)
    assert lt.accel_source == "tractor (Ax)"
    np.testing.assert_array_equal(lt.trailer_accel_mps2, run.accel_mps2)
    assert any("Ax_2" in w for w in lt.warnings)


def test_missing_measurements_leave_the_equations_only():
    lt = analyze_run(braking_run("BR10060", 10000, 60, drop=("Fz_H", "Fz_A3", "Fx_H")))
    s = lt.summary(VEHICLE)
    assert s["hitch_fz_measured_N"] is None and s["axle_load_measured_N"] is None
    assert s["implied_K2"] is None and s["peak_abs_hitch_fx_N"] is None
    assert s["hitch_fz_model_N"]["max"] > s["static_hitch_fz_N"]
    assert any("Fz_H" in w for w in lt.warnings) and any("Fz_A3" in w for w in lt.warnings)


def test_axle_load_from_the_two_wheels_when_no_axle_channel():
    t, ch = braking_channels(20000, 80)
    axle = ch.pop("Fz_A3")
    ch["Fz_L3"], ch["Fz_R3"] = 0.4 * axle, 0.6 * axle
    lt = analyze_run(run_from_arrays("BR20080", t, ch))
    assert lt.axle_load_channel == "Fz_L3+Fz_R3"
    np.testing.assert_allclose(lt.axle_load_measured_N, axle)


def test_axle_load_in_kn_is_converted():
    t, ch = braking_channels(20000, 80)
    ch["Fz_A3"] = ch["Fz_A3"] / 1e3
    lt = analyze_run(run_from_arrays("BR20080", t, ch, units={"Fz_A3": "kN"}))
    np.testing.assert_allclose(lt.axle_load_measured_N, braking_channels(20000, 80)[1]["Fz_A3"])


def test_axle_load_with_an_unknown_unit_names_the_channel():
    t, ch = braking_channels(20000, 80)
    run = run_from_arrays("BR20080", t, ch, units={"Fz_A3": "furlong"})
    with pytest.raises(RunFormatError, match="Fz_A3"):
        analyze_run(run)


def test_grade_keeps_vertical_equilibrium():
    lt = analyze_run(braking_run("BR20080", 20000, 80), grade_deg=5.0)
    m2 = lt.semitrailer_mass_kg
    np.testing.assert_allclose(lt.hitch_fz_model_N + lt.axle_load_model_N,
                               m2 * G0 * math.cos(math.radians(5.0)))
    level = analyze_run(braking_run("BR20080", 20000, 80))
    assert lt.static_hitch_fz_N < level.static_hitch_fz_N  # uphill shifts load to the axle


def test_trend_recovers_slope_and_says_linear_not_proportional():
    analysis = analyze_runs(nine_runs(fx_per_kmh=300.0))
    assert analysis.payloads_kg == [10000.0, 20000.0, 30000.0]
    for payload in analysis.payloads_kg:
        fx = analysis.trend(payload, "peak_abs_hitch_fx_N")
        m2 = DEFAULT_TRAILER_TARE_KG + payload
        assert fx.speeds_kmh == (60.0, 80.0, 100.0)
        assert fx.slope_per_kmh == pytest.approx(300.0, rel=1e-9)
        assert fx.intercept == pytest.approx(0.2 * m2 * 0.5 * G0, rel=1e-9)
        assert fx.r2 == pytest.approx(1.0, abs=1e-12)
        assert fx.change_pct == pytest.approx(300.0 * 40 / (fx.intercept + 300.0 * 60) * 100)
        assert fx.proportional_change_pct == pytest.approx(200 / 3)
        assert 0.0 < fx.elasticity < 0.8
        assert "less than in proportion" in fx.verdict
        dw = analysis.trend(payload, "peak_abs_load_transfer_N")
        assert dw.slope_per_kmh == 0.0 and dw.r2 is None
        assert "same at every speed" in dw.verdict


def test_trend_says_proportional_when_the_line_goes_through_the_origin():
    runs = [braking_run(f"BR20{s:03d}", 20000, s, fx_static_share=0.0, fx_per_kmh=500.0)
            for s in (60, 80, 100)]
    fx = analyze_runs(runs).trend(20000.0, "peak_abs_hitch_fx_N")
    assert fx.intercept == pytest.approx(0.0, abs=1e-6)
    assert fx.elasticity == pytest.approx(1.0)
    assert fx.change_pct == pytest.approx(fx.proportional_change_pct)
    assert fx.verdict.startswith("peak |F_xh| grows in proportion to speed")


def test_trend_with_noisy_peaks_reports_r2_below_one():
    runs = [braking_run(f"BR20{s:03d}", 20000, s, fx_per_kmh=k)
            for s, k in ((60, 300.0), (80, 150.0), (100, 320.0))]
    fx = analyze_runs(runs).trend(20000.0, "peak_abs_hitch_fx_N")
    peaks = np.array(fx.values)
    slope, intercept = np.polyfit([60.0, 80.0, 100.0], peaks, 1)
    assert fx.slope_per_kmh == pytest.approx(slope)
    assert fx.intercept == pytest.approx(intercept)
    assert 0.0 < fx.r2 < 0.95
    assert "not linear in speed" in fx.verdict


def test_a_perfect_line_that_barely_moves_is_independent_of_speed():
    runs = [braking_run(f"BR20{s:03d}", 20000, s, fx_per_kmh=2.0) for s in (60, 80, 100)]
    fx = analyze_runs(runs).trend(20000.0, "peak_abs_hitch_fx_N")
    assert fx.r2 == pytest.approx(1.0)
    assert abs(fx.change_pct) < 1.0 and fx.elasticity < 0.02
    assert "practically independent of speed" in fx.verdict


def test_falling_trend():
    runs = [braking_run(f"BR20{s:03d}", 20000, s, fx_per_kmh=k)
            for s, k in ((60, 600.0), (80, 300.0), (100, 60.0))]
    fx = analyze_runs(runs).trend(20000.0, "peak_abs_hitch_fx_N")
    assert fx.slope_per_kmh < 0 and fx.r2 > 0.95
    assert "falls with speed" in fx.verdict


def test_two_speeds_do_not_test_linearity():
    runs = [braking_run(f"BR20{s:03d}", 20000, s) for s in (60, 100)]
    fx = analyze_runs(runs).trend(20000.0, "peak_abs_hitch_fx_N")
    assert fx.n == 2 and "not tested" in fx.verdict


def test_runs_without_payload_or_speed():
    t, ch = braking_channels(20000, 80)
    no_payload = run_from_arrays("stop-a", t, ch, speed_kmh=80.0)
    no_speed = run_from_arrays("stop-b", t, {k: v for k, v in ch.items() if k != "Vx"},
                               payload_kg=20000.0)
    analysis = analyze_runs([no_payload, no_speed])
    assert analysis.run("stop-a").semitrailer_mass_kg == VEHICLE.m2_kg
    assert any("no payload" in w for w in analysis.run("stop-a").warnings)
    assert [t.payload_kg for t in analysis.trends] == [None, None, None]  # one per quantity
    assert any("stop-b" in w and "speed" in w for w in analysis.warnings)


def test_no_runs_is_an_error():
    with pytest.raises(ValueError, match="no runs"):
        analyze_runs([])


def test_to_dict_is_strict_json_and_series_are_optional():
    analysis = analyze_runs(nine_runs()[:3])
    d = json.loads(json.dumps(analysis.to_dict(), allow_nan=False))
    assert [r["name"] for r in d["runs"]] == ["BR10060", "BR10080", "BR10100"]
    assert "series" not in d["runs"][0]
    assert {t["quantity"] for t in d["trends"]} == {"peak_abs_hitch_fx_N", "rms_hitch_fx_N",
                                                    "peak_abs_load_transfer_N"}
    full = analysis.to_dict(series=True)
    s = full["runs"][1]["series"]
    assert len(s["time_s"]) == analysis.runs[1].time_s.size
    assert s["load_transfer_N"][0] == 0.0


def test_markdown_lists_every_run_and_verdict():
    runs = nine_runs()
    md = render_analysis_markdown(analyze_runs(runs))
    for r in runs:
        assert f"| {r.name} |" in md
    assert md.count("peak |F_xh| grows linearly with speed but less than in proportion") == 3
    # Table cells with |F_xh| are escaped so the table keeps its columns.
    table = [line for line in md.splitlines() if line.startswith("| 10 t |")]
    assert table and all(line.count(" | ") == 8 for line in table)


def test_write_analysis_writes_json_markdown_and_plots(tmp_path):
    runs = nine_runs()[:3:2]
    written = write_analysis(analyze_runs(runs), tmp_path)
    assert json.loads((tmp_path / "analysis.json").read_text())["runs"][0]["name"] == "BR10060"
    md = (tmp_path / "analysis.md").read_text()
    assert "](plots/peaks_vs_speed.png)" in md
    for name in ("peaks_vs_speed", "load_transfer_BR10060", "load_transfer_BR10100"):
        for ext in ("png", "svg"):
            assert written[f"plots/{name}.{ext}"].is_file()
            assert f"plots/{name}.{ext}" in written


def test_write_analysis_without_plots(tmp_path):
    runs = nine_runs()[:2]
    written = write_analysis(analyze_runs(runs), tmp_path, plots=False)
    assert sorted(written) == ["analysis.json", "analysis.md"]
    assert not (tmp_path / "plots").exists()
