"""Plots: deterministic names and bytes, the right content, no pyplot state."""

from __future__ import annotations

import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np

from model.hitch import get_model
from model.run import run_from_arrays
from optim import plots
from optim.analysis import analyze_runs
from optim.result import FitReport, LoadCaseFit, PSOInfo

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SVG_NS = "{http://www.w3.org/2000/svg}"


def velocity_run(name, payload_kg, speed_kmh, theta, dt=0.05):
    """A run whose F_xh is exactly the velocity model with ``theta``."""
    t = np.arange(0.0, 8.0 + dt / 2, dt)
    ramp = np.clip((t - 1.0) / 0.5, 0.0, 1.0)
    v = np.maximum(speed_kmh / 3.6 - 4.0 * np.clip(t - 1.0, 0, None), 0.0)
    ax_g = -0.45 * ramp * (v > 0)
    ch = {"Vx": v * 3.6, "Ax": ax_g, "Fz_H": 1.4e5 - 2.0e4 * ax_g, "Pbk_Con": 8.0 * ramp * (v > 0),
          "Fx_H": np.zeros_like(t)}
    run = run_from_arrays(name, t, ch)
    fx = get_model("velocity").predict(np.asarray(theta)[None], run)[0]
    ch["Fx_H"] = fx
    return run_from_arrays(name, t, ch)


THETA = {"A21": 150.0, "A22": 2.5e4, "A23": 3.0, "B24": 0.1, "C25": 2.0e3, "O_ff": 500.0}


def load_case(payload_kg, runs, scale=1.0, history=((5e4, 2e4, 1e4), (6e4, 1.5e4, 1e4))):
    params = {k: v * scale for k, v in THETA.items()}
    return LoadCaseFit(
        payload_kg=payload_kg, runs=[r.name for r in runs], model="velocity",
        parameters=params, std_errors={k: abs(v) * 0.05 for k, v in params.items()},
        correlation={}, cost_rms_N=1e4, oracle_cost_rms_N=9.9e3,
        pso=PSOInfo(particles=10, iterations_run=6, restarts=2, seed=0,
                    best_costs=[1e4, 1e4], history=[list(h) for h in history], best_restart=1),
        units={"A21": "N s/m", "A22": "kg", "A23": "N/m", "B24": "1", "C25": "N/MPa", "O_ff": "N"},
        oracle_parameters=params,
    )


def test_safe_names_and_payload_slugs():
    assert plots.safe_name("BR20080") == "BR20080"
    assert plots.safe_name("../run 1/ä") == "_run_1__"
    assert plots.fit_plot_name("a b") == "fit_a_b"
    assert plots.convergence_plot_name(20000.0) == "convergence_20000kg"
    assert plots.convergence_plot_name(12500.5) == "convergence_12500p5kg"
    assert plots.convergence_plot_name(None) == "convergence_all"
    assert plots.load_transfer_plot_name("BR10060") == "load_transfer_BR10060"


def test_save_figure_is_png_and_dateless_svg_and_reproducible(tmp_path):
    t = np.linspace(0, 5, 200)
    first = plots.save_figure(plots.fit_figure(t, np.sin(t), np.sin(t) + 0.1), tmp_path / "a", "fit_x")
    again = plots.save_figure(plots.fit_figure(t, np.sin(t), np.sin(t) + 0.1), tmp_path / "b", "fit_x")
    png, svg = first
    assert png.name == "fit_x.png" and svg.name == "fit_x.svg"
    assert png.read_bytes().startswith(PNG_MAGIC)
    root = ET.parse(svg).getroot()
    assert root.tag == f"{SVG_NS}svg"
    assert b"dc:date" not in svg.read_bytes()
    assert png.read_bytes() == again[0].read_bytes()
    assert svg.read_bytes() == again[1].read_bytes()


def test_fit_figure_draws_measured_fitted_and_residual():
    t = np.linspace(0, 5, 101)
    measured, fitted = -1e4 * t, -1e4 * t + 2e3
    window = (t >= 1.0) & (t <= 4.0)
    fig = plots.fit_figure(t, measured, fitted, others={"legacy": fitted - 5e3}, window=window,
                           onset_s=1.0, model="velocity")
    top, bottom = fig.axes
    labels = [line.get_label() for line in top.get_lines()]
    assert labels[:3] == ["measured", "velocity (fitted)", "legacy (fitted)"]
    residuals = [line.get_ydata() for line in bottom.get_lines() if len(line.get_ydata()) == t.size]
    assert any(np.allclose(r, 2.0) for r in residuals)  # kN
    assert any(np.allclose(r, -3.0) for r in residuals)
    assert len(top.patches) == 2  # outside the window shaded on both sides


def test_convergence_figure_has_one_line_per_restart_on_a_log_scale():
    fig = plots.convergence_figure([[5.0, 2.0, 1.0], [4.0, 1.5, 1.2, 1.1]], best_restart=0,
                                   oracle_cost_N=0.9)
    (ax,) = fig.axes
    assert ax.get_yscale() == "log"
    labels = [line.get_label() for line in ax.get_lines()]
    assert labels == ["restart 0 (kept)", "restart 1", "least-squares optimum"]
    np.testing.assert_array_equal(ax.get_lines()[1].get_xdata(), [1, 2, 3, 4])


def test_coefficients_figure_one_panel_per_parameter_with_error_bars():
    runs = [velocity_run("BR10060", 10000, 60, list(THETA.values()))]
    cases = [load_case(p, runs, scale=s) for p, s in ((10000.0, 1.0), (20000.0, 1.5), (30000.0, 2.0))]
    cases[1].fixed = {"O_ff": 750.0}
    cases[1].std_errors["O_ff"] = None
    fig = plots.coefficients_figure(cases)
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in visible] == list(THETA)
    a22 = visible[1]
    assert a22.get_ylabel() == "kg"
    (points, *_), = [c.lines for c in a22.containers]
    np.testing.assert_allclose(points.get_xdata(), [10, 20, 30])
    np.testing.assert_allclose(points.get_ydata(), [2.5e4, 3.75e4, 5e4])
    off = visible[5]
    fixed = [line for line in off.get_lines() if line.get_label() == "fixed"]
    assert fixed and np.allclose(fixed[0].get_xdata(), [20])


def test_write_fit_plots_names_and_predictions(tmp_path):
    theta = list(THETA.values())
    runs = [velocity_run(f"BR20{s:03d}", 20000, s, theta) for s in (60, 100)]
    report = FitReport(model="velocity", settings={"window_s": [0.0, 5.0]},
                       load_cases=[load_case(20000.0, runs)])
    preds = plots.fit_predictions(report, runs)
    for r in runs:
        np.testing.assert_allclose(preds[r.name]["velocity"], r.hitch_fx_N, rtol=1e-12, atol=1e-6)
    written = plots.write_fit_plots(report, runs, tmp_path)
    assert sorted(written) == ["coefficients", "convergence_20000kg", "fit_BR20060", "fit_BR20100"]
    for png, svg in written.values():
        assert png.parent == tmp_path and png.read_bytes().startswith(PNG_MAGIC) and svg.is_file()


def test_colliding_run_names_get_distinct_files(tmp_path):
    theta = list(THETA.values())
    runs = [velocity_run("run a", 20000, 60, theta), velocity_run("run_a", 20000, 80, theta)]
    written = plots.write_analysis_plots(analyze_runs(runs), tmp_path)
    assert {"load_transfer_run_a", "load_transfer_run_a-2"} <= set(written)


def test_analysis_plots(tmp_path):
    theta = list(THETA.values())
    runs = [velocity_run(f"BR{p:02d}{s:03d}", p * 1000, s, theta) for p in (10, 20) for s in (60, 80)]
    analysis = analyze_runs(runs)
    fig = plots.peaks_vs_speed_figure(analysis)
    left, middle, right = fig.axes
    assert middle.get_ylabel().startswith("RMS F_xh")
    assert left.get_xlabel() == "initial speed (km/h)"
    assert len(left.get_legend().get_texts()) == 2  # one entry per payload
    written = plots.write_analysis_plots(analysis, tmp_path, run_names=["BR10060"])
    assert sorted(written) == ["load_transfer_BR10060", "peaks_vs_speed"]
    lt = plots.load_transfer_figure(analysis.run("BR10060"))
    labels = [line.get_label() for line in lt.axes[0].get_lines()]
    assert labels == ["measured (Fz_H)", "Eq. 2"]


def test_plotting_never_imports_pyplot(tmp_path):
    code = f"""
import sys, numpy as np
from optim import plots
t = np.linspace(0, 1, 50)
plots.save_figure(plots.fit_figure(t, t, t), {str(tmp_path)!r}, "a")
plots.save_figure(plots.convergence_figure([[3.0, 2.0]]), {str(tmp_path)!r}, "b")
assert "matplotlib.pyplot" not in sys.modules, "pyplot imported"
"""
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)
