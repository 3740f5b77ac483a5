"""Plots: deterministic names and bytes, the right content, no pyplot state."""

from __future__ import annotations

import io
import re
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
from matplotlib.ticker import FixedFormatter

from model.hitch import get_model
from model.run import run_from_arrays
from optim import figures, plots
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


def test_long_run_names_give_short_distinct_stable_file_names(tmp_path):
    """250 characters would make ``fit_<name>.png`` longer than the 255 bytes file systems
    allow: the fragment is cut and ends in a hash of the full name."""
    long = "BR20060_" + "x" * 242
    assert len(long) == 250
    shared = "y" * 150
    a, b = shared + "_first_condition", shared + "_second_condition"
    names = [plots.safe_name(n) for n in (long, a, b)]
    assert len(set(names)) == 3
    assert all(len(n) <= plots.SAFE_NAME_MAX for n in names)
    assert names[0].startswith("BR20060_xxx") and names[1].startswith("y" * 80)
    assert all(re.fullmatch(r"[A-Za-z0-9._-]+", n) for n in names)
    assert plots.safe_name(long) == names[0]  # stable: the service serves plots by these names
    # Exactly SAFE_NAME_MAX characters are kept as they are.
    assert plots.safe_name("z" * plots.SAFE_NAME_MAX) == "z" * plots.SAFE_NAME_MAX
    for plot in (plots.fit_plot_name(long), plots.load_transfer_plot_name(long)):
        assert len(plot) <= 120
    theta = list(THETA.values())
    runs = [velocity_run(n, 20000, s, theta) for n, s in ((a, 60), (b, 80), (long, 100))]
    written = plots.write_analysis_plots(analyze_runs(runs), tmp_path)
    report = FitReport(model="velocity", settings={}, load_cases=[load_case(20000.0, runs)])
    written.update(plots.write_fit_plots(report, runs, tmp_path))
    expected = {p(n) for n in (a, b, long)
                for p in (plots.fit_plot_name, plots.load_transfer_plot_name)}
    assert expected <= set(written)
    for png, svg in written.values():
        assert png.is_file() and svg.is_file() and len(png.name.encode()) <= 124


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
from optim import figures, plots
t = np.linspace(0, 1, 50)
plots.save_figure(plots.fit_figure(t, t, t), {str(tmp_path)!r}, "a")
plots.save_figure(plots.convergence_figure([[3.0, 2.0]]), {str(tmp_path)!r}, "b")
assert "matplotlib.pyplot" not in sys.modules, "pyplot imported"
"""
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)


# -- speed measures: each must leave the picture as it was ----------------------------------------

def spiky_signal(n, seed=0):
    rng = np.random.default_rng(seed)
    y = np.cumsum(rng.standard_normal(n))
    y[n // 3] += 500.0  # one-sample spikes a decimation must not lose
    y[2 * n // 3] -= 500.0
    return y


def test_pixel_columns_keep_each_columns_extremes_and_the_ends():
    n, cols = 12_001, 500
    x = np.linspace(0.0, 12.0, n)
    y = spiky_signal(n)
    xs, ys = plots.PixelColumns(x, cols).reduce(y)
    assert 2 * cols <= xs.size <= 4 * cols
    assert np.all(np.diff(xs) > 0)  # still a line in time order, through original samples
    np.testing.assert_array_equal(ys, np.interp(xs, x, y))
    assert (xs[0], xs[-1]) == (x[0], x[-1])
    full_col = np.minimum((x - x[0]) / (x[-1] - x[0]) * cols, cols - 1).astype(int)
    kept_col = np.minimum((xs - x[0]) / (x[-1] - x[0]) * cols, cols - 1).astype(int)
    for c in (0, 1, cols // 3, cols // 2, 2 * cols // 3, cols - 1):
        assert ys[kept_col == c].max() == y[full_col == c].max()
        assert ys[kept_col == c].min() == y[full_col == c].min()
    assert ys.max() == y.max() and ys.min() == y.min()  # the spikes


def test_pixel_columns_leave_short_unsorted_or_non_finite_lines_whole():
    x = np.linspace(0.0, 1.0, 1000)
    y = spiky_signal(1000)
    for xx, yy, cols in ((x, y, 400), (x[::-1], y, 100)):  # too few samples; x not sorted
        xs, ys = plots.PixelColumns(xx, cols).reduce(yy)
        np.testing.assert_array_equal(xs, xx)
        np.testing.assert_array_equal(ys, yy)
    with_nan = y.copy()
    with_nan[10] = np.nan
    xs, ys = plots.PixelColumns(x, 100).reduce(with_nan)
    assert xs.size == 1000 and np.isnan(ys[10])


def test_fit_figure_at_1khz_draws_fewer_points_with_the_full_envelope():
    t = np.arange(0.0, 12.0 + 5e-4, 1e-3)
    measured = spiky_signal(t.size) * 100.0
    fitted = measured + 2e3 * np.sin(7 * t)
    fig = plots.fit_figure(t, measured, fitted)
    top, bottom = fig.axes
    drawn = top.get_lines()[0]
    assert drawn.get_label() == "measured"
    assert len(drawn.get_xdata()) < t.size / 3
    assert drawn.get_ydata().max() == measured.max() / 1e3
    assert drawn.get_ydata().min() == measured.min() / 1e3
    residual = bottom.get_lines()[0].get_ydata()
    np.testing.assert_allclose([residual.min(), residual.max()],
                               [np.min(fitted - measured) / 1e3, np.max(fitted - measured) / 1e3])


def _svg_and_png(fig, tmp_path, name):
    png, svg = plots.save_figure(fig, tmp_path, name)
    return png.read_bytes(), svg.read_bytes()


def test_a_reused_figure_writes_the_same_files_as_a_new_one(tmp_path):
    t = np.linspace(0, 8, 321)
    a = dict(time_s=t, measured_N=-3e4 * np.sin(t), fitted_N=-2.9e4 * np.sin(t), title="first",
             others={"legacy": -2.5e4 * np.sin(t)}, window=t < 6, onset_s=1.0)
    b = dict(time_s=t[:200] * 1.5, measured_N=5e4 * np.cos(t[:200]), fitted_N=4.8e4 * np.cos(t[:200]),
             title="second", model="velocity")
    first = plots.fit_figure(**a)
    _svg_and_png(first, tmp_path / "old", "a")
    reused = plots.fit_figure(**b, reuse=first)
    assert reused is first
    assert [line.get_label() for line in reused.axes[0].get_lines()] == ["measured",
                                                                         "velocity (fitted)"]
    assert _svg_and_png(reused, tmp_path / "reused", "b") == _svg_and_png(
        plots.fit_figure(**b), tmp_path / "new", "b")

    conv = plots.convergence_figure([[9.0, 5.0, 4.0], [8.0, 3.0]], best_restart=1, oracle_cost_N=2.0)
    _svg_and_png(conv, tmp_path / "old", "c")
    again = plots.convergence_figure([[7.0, 6.0, 1.0]], best_restart=0, reuse=conv)
    assert again is conv and len(again.axes[0].get_lines()) == 1
    assert again.axes[0].get_lines()[0].get_color() == plots.convergence_figure(
        [[1.0]]).axes[0].get_lines()[0].get_color()  # the colour cycle starts over
    assert _svg_and_png(again, tmp_path / "reused", "c") == _svg_and_png(
        plots.convergence_figure([[7.0, 6.0, 1.0]], best_restart=0), tmp_path / "new", "c")

    theta = list(THETA.values())
    analysis = analyze_runs([velocity_run("BR10060", 10000, 60, theta),
                             velocity_run("BR30100", 30000, 100, theta, dt=0.02)])
    lt = plots.load_transfer_figure(analysis.runs[0])
    _svg_and_png(lt, tmp_path / "old", "l")
    lt = plots.load_transfer_figure(analysis.runs[1], reuse=lt)
    assert _svg_and_png(lt, tmp_path / "reused", "l") == _svg_and_png(
        plots.load_transfer_figure(analysis.runs[1]), tmp_path / "new", "l")
    # Another kind of figure is not reused.
    assert plots.fit_figure(**b, reuse=lt) is not lt


def test_save_figure_leaves_the_ticks_automatic(tmp_path):
    fig = plots.fit_figure(np.linspace(0, 5, 100), np.arange(100.0), np.arange(100.0))
    before = [type(ax.yaxis.get_major_locator()) for ax in fig.axes]
    plots.save_figure(fig, tmp_path, "a")
    assert [type(ax.yaxis.get_major_locator()) for ax in fig.axes] == before
    assert not any(isinstance(ax.yaxis.get_major_formatter(), FixedFormatter)
                   for ax in fig.axes)


def test_png_bytes_decode_to_the_pixels_given():
    from PIL import Image

    rng = np.random.default_rng(1)
    opaque = rng.integers(0, 256, (37, 53, 4), dtype=np.uint8)
    opaque[:, :, 3] = 255
    clear = opaque.copy()
    clear[5:9, 7:20, 3] = 40
    for rgba, mode in ((opaque, "RGB"), (clear, "RGBA")):
        data = plots.png_bytes(rgba, dpi=110)
        assert data.startswith(PNG_MAGIC) and data == plots.png_bytes(rgba.copy(), dpi=110)
        with Image.open(io.BytesIO(data)) as img:
            assert img.mode == mode and img.size == (53, 37)
            assert round(img.info["dpi"][0]) == 110
            np.testing.assert_array_equal(np.asarray(img.convert("RGBA")), rgba)


def _text_boxes(fig):
    renderer = fig.canvas.get_renderer()
    boxes = []
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        (x0, x1), (y0, y1) = sorted(ax.get_xlim()), sorted(ax.get_ylim())
        labels = [t for t in ax.get_xticklabels() if x0 <= t.get_position()[0] <= x1]
        labels += [t for t in ax.get_yticklabels() if y0 <= t.get_position()[1] <= y1]
        texts = [ax.title, ax.xaxis.label, ax.yaxis.label, ax.xaxis.get_offset_text(),
                 ax.yaxis.get_offset_text(), *labels]
        boxes += [(ax, t, t.get_window_extent(renderer)) for t in texts
                  if t.get_visible() and t.get_text()]
    return boxes


def assert_labels_readable(fig, name):
    """Every text inside the figure, no axis label on a tick label, as the files are drawn."""
    with figures.ready_to_save(fig):
        fig.canvas.draw()
        frame = fig.bbox
        boxes = _text_boxes(fig)
        for _, text, box in boxes:
            assert frame.x0 <= box.x0 and box.x1 <= frame.x1, (name, text.get_text())
            assert frame.y0 <= box.y0 and box.y1 <= frame.y1, (name, text.get_text())
        for ax, text, box in boxes:
            if text not in (ax.xaxis.label, ax.yaxis.label):
                continue
            ticks = [b for a, t, b in boxes if a is ax and t in
                     (*ax.get_xticklabels(), *ax.get_yticklabels())]
            assert ticks and not any(box.overlaps(b) for b in ticks), (name, text.get_text())
        return [ax.get_position().x0 for ax in fig.axes]


def test_fixed_margins_keep_every_label_inside_the_figure_and_clear_of_the_tick_labels():
    theta = list(THETA.values())
    runs = [velocity_run(f"BR{p:02d}{s:03d}", p * 1000, s, theta) for p in (10, 30) for s in (60, 100)]
    analysis = analyze_runs(runs)
    figures = {
        "fit": plots.fit_figure(runs[0].time_s, runs[0].hitch_fx_N, runs[0].hitch_fx_N * 1.01,
                                title="BR10060 (10 t): NRMSE 1.00 %, R² 0.9999, thesis metric 0.01 %",
                                others={"legacy": runs[0].hitch_fx_N * 0.9}),
        "convergence": plots.convergence_figure([[3e5, 2e4, 9e3], [4e5, 1e4]], best_restart=0,
                                                oracle_cost_N=8e3, title="PSO convergence, 10 t"),
        "coefficients": plots.coefficients_figure(
            [load_case(p * 1e3, runs, scale=p / 10) for p in (10, 20, 30)], title="coefficients"),
        "peaks": plots.peaks_vs_speed_figure(analysis),
        "load transfer": plots.load_transfer_figure(analysis.runs[0]),
    }
    for name, fig in figures.items():
        assert_labels_readable(fig, name)


def test_margins_grow_for_wide_tick_labels_and_only_then():
    t = np.linspace(0, 8, 161)
    usual = plots.fit_figure(t, -8e4 * np.sin(t), -7.9e4 * np.sin(t))
    left_usual = assert_labels_readable(usual, "usual")
    assert left_usual == [ax.get_position().x0 for ax in usual.axes]  # nothing moved
    for name, y in (("five digits", np.linspace(-15e6, 12e6, 161)),  # -15000 kN
                    ("decimals", -79.3e3 + 60.0 * np.sin(t))):  # -79.32 ... -79.24 kN
        fig = plots.fit_figure(t, y, y * 1.0001, title=name)
        left = assert_labels_readable(fig, name)
        assert left[0] > left_usual[0], name  # made room while drawing...
        assert fig.axes[0].get_position().x0 == left_usual[0]  # ...and gave it back
    cases = [load_case(p * 1e3, [], scale=s) for p, s in ((10, 1.0), (20, -3.0), (30, 2.0))]
    for lc in cases:
        lc.parameters["A23"] = -123456.7 * lc.parameters["A23"]  # "-600000"-wide labels
    assert_labels_readable(plots.coefficients_figure(cases), "coefficients")


# -- plots named without drawing, drawn one at a time ---------------------------------------------

def small_report_data():
    """A report of two load cases (two runs each, a window, compared models) and its analysis."""
    theta = list(THETA.values())
    runs = [velocity_run(f"BR{p:02d}{s:03d}", p * 1000, s, theta) for p in (10, 20) for s in (60, 80)]
    cases = [load_case(p * 1000.0, [r for r in runs if r.name.startswith(f"BR{p:02d}")])
             for p in (10, 20)]
    cases[1].fixed = {"O_ff": 500.0}
    report = FitReport(model="velocity", settings={"window_s": [0.0, 5.0]}, load_cases=cases)
    return report, runs, analyze_runs(runs)


def test_plot_data_names_every_plot_the_writers_draw(tmp_path):
    report, runs, analysis = small_report_data()
    data = plots.plot_data(report, runs, analysis)
    written = plots.write_fit_plots(report, runs, tmp_path)
    written.update(plots.write_analysis_plots(analysis, tmp_path))
    assert data.names == list(written)
    assert data.names[:3] == ["fit_BR10060", "fit_BR10080", "convergence_10000kg"]
    assert {data.kind(n) for n in data.names} == {"fit", "convergence", "coefficients",
                                                  "peaks_vs_speed", "load_transfer"}
    assert plots.plot_data(report).names == ["convergence_10000kg", "convergence_20000kg",
                                             "coefficients"]  # no runs: no run plots


def test_a_plot_drawn_from_its_saved_data_is_the_plot_the_writer_drew(tmp_path):
    report, runs, analysis = small_report_data()
    data = plots.plot_data(report, runs, analysis)
    written = plots.write_plots(data, tmp_path / "all")  # PNG and SVG, figures reused
    path = data.save(tmp_path / plots.PLOT_DATA_FILE)
    assert plots.read_plot_names(path) == data.names
    for name in data.names:
        one = plots.PlotData.load(path, names=[name])
        assert one.names == [name]
        files = figures.figure_bytes(plots.draw_plot(one, name))
        assert files["png"] == written[name][0].read_bytes(), name
        assert files["svg"] == written[name][1].read_bytes(), name
        # one format alone is the same file as when both are drawn
        assert figures.figure_bytes(plots.draw_plot(one, name), ("svg",)) == {"svg": files["svg"]}


def test_the_saved_data_holds_a_shared_series_once(tmp_path):
    report, runs, analysis = small_report_data()
    data = plots.plot_data(report, runs, analysis)
    path = data.save(tmp_path / "d.npz")
    with np.load(path) as npz:
        stored = [k for k in npz.files if k != "index"]
        n_series = sum(npz[k].size for k in stored)
    # a fit plot: time, measured, fitted, window; a load-transfer plot: five series and the
    # time axis it shares with the run; histories: a few points each
    n = runs[0].n_samples
    assert n_series < 4 * (4 + 5) * n + 100


def test_unreadable_plot_data_is_a_clear_error(tmp_path):
    report, runs, analysis = small_report_data()
    path = plots.plot_data(report, runs, analysis).save(tmp_path / "d.npz")
    with np.testing.assert_raises(KeyError) as caught:
        plots.PlotData.load(path, names=["fit_nope"])
    assert "fit_nope" in str(caught.exception) and "fit_BR10060" in str(caught.exception)
    data = plots.PlotData.load(path)
    with np.testing.assert_raises(KeyError):
        plots.draw_plot(data, "fit_nope")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    not_npz = tmp_path / "text.npz"
    not_npz.write_text("no plot data here")
    other = tmp_path / "other.npz"
    np.savez(other, x=np.arange(3))
    future = tmp_path / "future.npz"
    np.savez(future, index=np.frombuffer(b'{"version": 99, "plots": []}', dtype=np.uint8))
    cases = {truncated: "not a readable", not_npz: "not a readable", other: "no index",
             future: "version 99", tmp_path / "missing.npz": "no such"}
    for bad, words in cases.items():
        for read in (plots.PlotData.load, plots.read_plot_names):
            try:
                read(bad)
            except plots.PlotDataError as exc:
                assert str(bad) in str(exc) and words in str(exc), exc
            else:
                raise AssertionError(f"{bad} was read")
