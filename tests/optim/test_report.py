"""Report rendering: JSON, Markdown, HTML, CSV and the Table-3-style text of real fit results."""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import re
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from model.hitch import get_model
from model.run import run_from_arrays
from optim import plots as plotting
from optim.analysis import analyze_runs
from optim.fit import FitOptions, fit_runs
from optim.report import (
    per_run_csv,
    render_html,
    render_markdown,
    table3_rows,
    table3_text,
    write_report,
)
from optim.result import (
    CrossValidationFold,
    FitReport,
    LoadCaseFit,
    ModelComparison,
    PerRunMetrics,
    PolishInfo,
    PSOInfo,
)

THETA = np.array([180.0, 2.2e4, 2.5, 0.08, 2.5e3, 400.0])  # A21 A22 A23 B24 C25 O_ff


def braking_run(name, payload_kg, speed_kmh, *, seed, dt=0.05, noise_N=800.0, label=False):
    """A stop whose F_xh is the velocity model with ``THETA`` (scaled by payload) plus noise;
    ``label``: give the run its payload and speed (else they come from a thesis-style name)."""
    build = {"payload_kg": float(payload_kg), "speed_kmh": float(speed_kmh)} if label else {}
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 9.0 + dt / 2, dt)
    ramp = np.clip((t - 1.0) / 0.6, 0.0, 1.0)
    v = np.maximum(speed_kmh / 3.6 - 4.5 * np.clip(t - 1.2, 0, None), 0.0)
    moving = v > 0
    ax_g = -0.46 * ramp * moving + 0.01 * np.sin(3 * t)
    ch = {"Vx": v * 3.6, "Ax": ax_g, "Ax_2": ax_g * 1.01,
          "Fz_H": payload_kg * 5.0 + 9e4 - 1.5e4 * ax_g + 300 * np.cos(2 * t),
          "Pbk_Con": 7.5 * ramp * moving, "Fx_H": np.zeros_like(t)}
    probe = run_from_arrays(name, t, ch, **build)
    scale = np.array([1.0, payload_kg / 2e4, 1.0, 1.0, 1.0, 1.0])
    clean = get_model("velocity").predict((THETA * scale)[None], probe)[0]
    ch["Fx_H"] = clean + noise_N * rng.standard_normal(t.size)
    return run_from_arrays(name, t, ch, **build)


def _metrics(name, speed, pred, y):
    rms_m, rms_r = float(np.sqrt(np.mean(pred**2))), float(np.sqrt(np.mean(y**2)))
    res = pred - y
    rmse = float(np.sqrt(np.mean(res**2)))
    return PerRunMetrics(
        name=name, speed_kmh=speed, rms_model_N=rms_m, rms_reference_N=rms_r,
        rms_error_pct=abs(rms_m - rms_r) / rms_m * 100, rmse_N=rmse, nrmse_pct=rmse / rms_r * 100,
        r2=1 - float(np.sum(res**2) / np.sum((y - y.mean()) ** 2)),
        max_abs_error_N=float(np.max(np.abs(res))), n_samples=y.size)


def _lstsq(model, runs):
    X = np.concatenate([model.design(r) for r in runs])
    y = np.concatenate([r.hitch_fx_N for r in runs])
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    return theta, X, y


def lsq_report(runs, model_name="velocity", compare=("legacy",)) -> FitReport:
    """A FitReport made by ordinary least squares (the oracle) per payload, as the engine would."""
    load_cases, comparisons = [], []
    for payload in sorted({r.payload_kg for r in runs}):
        group = [r for r in runs if r.payload_kg == payload]
        model = get_model(model_name)
        theta, X, y = _lstsq(model, group)
        res = X @ theta - y
        cost = float(np.sqrt(np.mean(res**2)))
        cov = np.linalg.inv(X.T @ X) * float(res @ res) / (y.size - theta.size)
        se = np.sqrt(np.diag(cov))
        corr = cov / np.outer(se, se)
        names = model.param_names
        folds = []
        for held in group:
            rest = [r for r in group if r is not held]
            th, *_ = _lstsq(model, rest)
            m = _metrics(held.name, held.speed_kmh, model.design(held) @ th, held.hitch_fx_N)
            folds.append(CrossValidationFold(
                held_out=held.name, speed_kmh=held.speed_kmh, nrmse_pct=m.nrmse_pct,
                rmse_N=m.rmse_N, rms_error_pct=m.rms_error_pct, r2=m.r2,
                parameters=dict(zip(names, th.tolist(), strict=True))))
        history = [[cost * (1 + 2.0 / (i + 1) ** 2) for i in range(k)] for k in (30, 25, 28)]
        lc = LoadCaseFit(
            payload_kg=payload, runs=[r.name for r in group], model=model_name,
            parameters=dict(zip(names, theta.tolist(), strict=True)),
            std_errors=dict(zip(names, se.tolist(), strict=True)),
            correlation={a: {b: float(corr[i, j]) for j, b in enumerate(names)}
                         for i, a in enumerate(names)},
            cost_rms_N=cost, oracle_cost_rms_N=cost, oracle_gap_pct=0.0,
            oracle_parameters=dict(zip(names, theta.tolist(), strict=True)),
            pso_cost_rms_N=cost * 1.00002,
            pso=PSOInfo(particles=20, iterations_run=83, restarts=3, seed=7,
                        best_costs=[h[-1] for h in history], history=history,
                        iterations_per_restart=[30, 25, 28], stop_reasons=["stall"] * 3,
                        best_restart=0, spread_cost_rms_N=history[1][-1] - history[0][-1],
                        mode="sufficient-statistics"),
            polish=PolishInfo(success=True, message="ok", nfev=12, cost_before_rms_N=cost * 1.00002,
                              cost_after_rms_N=cost, accepted=True, condition_number=1.2e5),
            condition_number=1.2e5,
            per_run=[_metrics(r.name, r.speed_kmh, model.design(r) @ theta, r.hitch_fx_N)
                     for r in group],
            cross_validation=folds,
            units=dict(zip(names, model.param_units, strict=True)),
            bounds={n: [-1e6, 1e6] for n in names}, n_samples=y.size,
            warnings=[f"O_ff and B24 trade off (correlation {corr[5, 3]:+.3f})"],
        )
        load_cases.append(lc)
        costs = {model_name: cost}
        params, nrmse, thesis = {}, {model_name: {}}, {model_name: {}}
        for m in lc.per_run:
            nrmse[model_name][m.name], thesis[model_name][m.name] = m.nrmse_pct, m.rms_error_pct
        for other in compare:
            om = get_model(other)
            th, Xo, yo = _lstsq(om, group)
            costs[other] = float(np.sqrt(np.mean((Xo @ th - yo) ** 2)))
            params[other] = dict(zip(om.param_names, th.tolist(), strict=True))
            nrmse[other], thesis[other] = {}, {}
            for r in group:
                m = _metrics(r.name, r.speed_kmh, om.design(r) @ th, r.hitch_fx_N)
                nrmse[other][r.name], thesis[other][r.name] = m.nrmse_pct, m.rms_error_pct
        comparisons.append(ModelComparison(
            payload_kg=payload, model=model_name, cost_rms_N=costs,
            improvement_pct={o: (costs[o] - cost) / costs[o] * 100 for o in compare},
            parameters=params, nrmse_pct=nrmse, rms_error_pct=thesis))
    return FitReport(
        model=model_name, settings={"particles": 20, "iterations": 200, "restarts": 3, "seed": 7,
                                    "window_s": None, "compare": list(compare)},
        load_cases=load_cases, comparison=comparisons, version="0.1.0",
        software={"hitchfit": "0.1.0", "numpy": np.__version__},
        inputs=[{"name": r.name, "sha256": f"{i:064x}", "format": r.format, "source": r.raw.source,
                 "payload_kg": r.payload_kg, "speed_kmh": r.speed_kmh, "n_samples": r.n_samples}
                for i, r in enumerate(runs)],
        input_sha256={r.name: f"{i:064x}" for i, r in enumerate(runs)},
        elapsed_s=1.5,
    )


@pytest.fixture(scope="module")
def runs():
    return [braking_run(f"BR{p:02d}{s:03d}", p * 1000, s, seed=p + s)
            for p in (10, 20) for s in (60, 80, 100)]


@pytest.fixture(scope="module")
def report(runs):
    return lsq_report(runs)


class _Checker(HTMLParser):
    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def __init__(self):
        super().__init__()
        self.stack, self.tags, self.errors = [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack.pop() != tag:
            self.errors.append(tag)


def _md_tables(md: str) -> list[list[str]]:
    tables, current = [], []
    for line in md.splitlines():
        if line.startswith("|"):
            current.append(line)
        elif current:
            tables.append(current)
            current = []
    return tables + ([current] if current else [])


def _cells(line: str) -> int:
    return len(re.split(r"(?<!\\)\|", line)) - 2


def test_table3_text_has_every_run_with_the_thesis_and_honest_metrics(report):
    text = table3_text(report)
    lines = text.splitlines()
    assert "RMS model (N)" in lines[1] and "thesis % error" in lines[1] and "NRMSE (%)" in lines[1]
    for lc in report.load_cases:
        for m in lc.per_run:
            (row,) = [line for line in lines if f"({m.name})" in line]
            mantissa, exponent = f"{m.rms_reference_N:.3e}".split("e")
            assert f"{mantissa}e{int(exponent)}" in row
            assert f"{m.nrmse_pct:.2f}" in row and f"{m.r2:.4f}" in row
    # The columns line up: every row as wide as the header.
    assert len({len(line) for line in lines[1:3 + len(table3_rows(report))]}) == 1
    mean = np.mean([m.nrmse_pct for lc in report.load_cases for m in lc.per_run])
    assert f"NRMSE {mean:.2f} %" in text
    assert "velocity vs legacy" in text


def test_per_run_csv_round_trips_full_precision(report):
    rows = list(csv.DictReader(io.StringIO(per_run_csv(report))))
    assert [r["run"] for r in rows] == [m.name for lc in report.load_cases for m in lc.per_run]
    for lc in report.load_cases:
        folds = {f.held_out: f for f in lc.cross_validation}
        comp = next(c for c in report.comparison if c.payload_kg == lc.payload_kg)
        for m in lc.per_run:
            row = next(r for r in rows if r["run"] == m.name)
            assert float(row["rmse_N"]) == m.rmse_N
            assert float(row["rms_error_pct"]) == m.rms_error_pct
            assert float(row["payload_kg"]) == lc.payload_kg
            assert float(row["cv_nrmse_pct"]) == folds[m.name].nrmse_pct
            assert float(row["legacy_nrmse_pct"]) == comp.nrmse_pct["legacy"][m.name]
            assert row["model"] == "velocity"


def test_markdown_has_the_sections_a_reader_needs(report, runs):
    md = render_markdown(report, analysis=analyze_runs(runs))
    for heading in ("# hitchfit report: model 'velocity'", "## Fit quality per run",
                    "## Model comparison", "## Load case 10 t:", "### Coefficients",
                    "### Correlations", "### Leave-one-speed-out cross-validation",
                    "## Load-transfer analysis", "## Inputs"):
        assert heading in md, heading
    lc = report.load_cases[0]
    a22 = lc.parameters["A22"]
    row = [line for line in md.splitlines() if line.startswith("| A22 |")][0]  # the 10 t case
    assert f"{a22:.6g}" in row and f"{lc.std_errors['A22']:.3g}" in row and "| kg |" in row
    assert lc.warnings[0] in md
    assert f"{report.input_sha256['BR10060']}" in md
    for table in _md_tables(md):
        assert len({_cells(line) for line in table}) == 1, table[0]


def test_markdown_flags_unidentifiable_pairs_and_hides_small_correlations(report):
    lc = report.load_cases[0]
    names = list(lc.parameters)
    corr = {a: {b: (1.0 if a == b else 0.05) for b in names} for a in names}
    corr["B24"]["O_ff"] = corr["O_ff"]["B24"] = -0.9993
    corr["A21"]["A22"] = corr["A22"]["A21"] = 0.42
    lc2 = LoadCaseFit.from_dict({**lc.to_dict(), "correlation": corr})
    md = render_markdown(FitReport(model="velocity", settings={}, load_cases=[lc2]))
    section = md.split("### Correlations")[1].split("###")[0]
    rows = [line for line in section.splitlines() if line.startswith("| ") and "parameters" not in line]
    assert rows[0].startswith("| B24, O_ff | -0.9993 | not separately identifiable |")
    assert rows[1].startswith("| A21, A22 | +0.4200 |")
    assert len(rows) == 2  # 0.05 is below the shown threshold


def test_nonlinear_load_case_says_there_is_no_oracle(report):
    d = report.load_cases[0].to_dict()
    d.update(oracle_cost_rms_N=None, oracle_gap_pct=None, oracle_parameters=None)
    md = render_markdown(FitReport(model="velocity", settings={}, load_cases=[LoadCaseFit.from_dict(d)]))
    assert "none: the model is nonlinear" in md


def test_html_is_well_formed_escaped_and_carries_the_same_numbers(report, runs):
    evil = "<script>alert('x')</script>"
    d = report.to_dict()
    d["load_cases"][0]["warnings"].append(evil)
    d["load_cases"][0]["runs"][0] = evil
    page = render_html(FitReport.from_dict(d), analysis=analyze_runs(runs))
    assert "<script>" not in page and "&lt;script&gt;" in page
    checker = _Checker()
    checker.feed(page)
    assert checker.errors == [] and checker.stack == []
    assert ("style", {}) in checker.tags and not any(t == "link" for t, _ in checker.tags)
    lc = report.load_cases[1]
    assert f"{lc.parameters['C25']:.6g}" in page
    m = lc.per_run[2]
    assert f"{m.nrmse_pct:.2f}" in page


def test_report_from_dict_renders_the_same(report, runs):
    analysis = analyze_runs(runs)
    again = FitReport.from_dict(json.loads(json.dumps(report.to_dict())))
    assert render_markdown(again, analysis=analysis.to_dict()) == render_markdown(report, analysis=analysis)
    assert table3_text(again) == table3_text(report)


def test_write_report_writes_every_file_and_links_existing_plots(tmp_path, report, runs):
    given = [runs[0], runs[5]]  # BR10060, BR20100: plots only for the runs at hand
    written = write_report(report, given, tmp_path)
    for name in ("report.json", "report.md", "report.html", "runs.csv"):
        assert written[name] == tmp_path / name and written[name].is_file()
    d = json.loads((tmp_path / "report.json").read_text())
    assert FitReport.from_dict(d).to_dict() == report.to_dict()
    assert [r["name"] for r in d["load_transfer"]["runs"]] == [r.name for r in given]
    md = (tmp_path / "report.md").read_text()
    linked = re.findall(r"\]\((plots/[^)]+)\)", md)
    expected = {"plots/fit_BR10060.png", "plots/convergence_20000kg.png", "plots/coefficients.png",
                "plots/peaks_vs_speed.png", "plots/load_transfer_BR20100.png"}
    assert expected <= set(linked)
    assert not any("BR10080" in rel or "BR20060" in rel for rel in linked)
    for rel in linked:
        assert (tmp_path / rel).is_file() and (tmp_path / rel).with_suffix(".svg").is_file()
        assert rel in written
    page = (tmp_path / "report.html").read_text()
    assert 'src="plots/fit_BR10060.png"' in page
    assert (tmp_path / "runs.csv").read_text() == per_run_csv(report)


def test_write_report_embeds_plots_and_can_skip_them(tmp_path, report, runs):
    one_case = FitReport.from_dict({**report.to_dict(), "load_cases": [report.load_cases[0].to_dict()],
                                    "comparison": []})
    written = write_report(one_case, [], tmp_path / "embedded", embed_plots=True)
    assert sorted(k for k in written if k.endswith(".png")) == [
        "plots/coefficients.png", "plots/convergence_10000kg.png"]  # no runs: no run plots
    page = written["report.html"].read_text()
    assert page.count("data:image/png;base64,") == 2 and 'src="plots/' not in page
    assert "Load-transfer analysis" not in page
    bare = write_report(report, runs, tmp_path / "bare", plots=False)
    assert sorted(bare) == ["report.html", "report.json", "report.md", "runs.csv"]
    assert "](plots/" not in bare["report.md"].read_text()


SMALL_FIT = {"compare": (), "cross_validate": False, "particles": 10, "iterations": 5, "restarts": 1}


def _table_rows(md: str, header_start: str) -> list[list[str]]:
    """Cells of the rows of the first Markdown table whose header starts with ``header_start``."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"| {header_start}"))
    rows = []
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split(" | ")])
    return rows


def test_write_report_for_runs_with_very_long_names(tmp_path):
    """250 characters (and two names alike in their first 150) used to make plot file names too
    long for the file system: the fit job failed while writing its report."""
    shared = "S" * 150
    names = ["L" * 250, shared + "_sixty", shared + "_eighty"]
    runs = [braking_run(n, 20000, v, seed=k, label=True)
            for k, (n, v) in enumerate(zip(names, (100, 60, 80), strict=True))]
    report = fit_runs(runs, FitOptions(**SMALL_FIT))
    written = write_report(report, runs, tmp_path)
    md = written["report.md"].read_text()
    linked = set(re.findall(r"\]\((plots/[^)]+)\)", md))
    fit_plots = {f"plots/{plotting.fit_plot_name(n)}.png" for n in names}
    lt_plots = {f"plots/{plotting.load_transfer_plot_name(n)}.png" for n in names}
    assert len(fit_plots) == 3 and len(lt_plots) == 3
    assert fit_plots | lt_plots <= linked
    for rel in linked:
        assert (tmp_path / rel).is_file() and len(rel.removeprefix("plots/")) <= 124
    assert all(n in md for n in names)  # the full names are still in the text


def test_fit_statistics_show_the_oracle_rounding_next_to_the_gap(runs, report):
    fitted = fit_runs(runs[:3], FitOptions(**SMALL_FIT)).load_cases[0]
    assert fitted.oracle_rounding_rms_N is not None and fitted.oracle_rounding_rms_N > 0
    stats = dict(_table_rows(render_markdown(FitReport(model="velocity", settings={},
                                                       load_cases=[fitted])), "statistic"))
    gap = stats["reported cost above the oracle"]
    assert gap.startswith(f"{fitted.oracle_gap_pct:.3g} %")
    mantissa = f"{fitted.oracle_rounding_rms_N:.2e}".split("e")[0]
    assert f"exact to ± {mantissa}" in gap
    # A gap inside the rounding bound says the two costs are equal; one outside does not.
    lc = report.load_cases[0]
    inside = dataclasses.replace(lc, oracle_gap_pct=1e-9,
                                 oracle_rounding_rms_N=1e-6 * lc.oracle_cost_rms_N)
    outside = dataclasses.replace(inside, oracle_gap_pct=1.0)
    for case, equal in ((inside, True), (outside, False)):
        rep = dataclasses.replace(report, load_cases=[case], comparison=[])
        row = dict(_table_rows(render_markdown(rep), "statistic"))["reported cost above the oracle"]
        assert "0.0001 %" in row and ("the costs are equal" in row) is equal
        assert "exact to ± " in render_html(rep)


def test_a_lag_shows_its_natural_frequency_after_the_coefficients_and_the_log_scaled_parameters(
        load_case_runs, made_by):
    """The lag's parameters are its delay and damping ratio: the report gives the natural
    frequency 2 zeta / tau with its error right after the coefficients, and names the parameters
    the swarm searched by their logarithm."""
    model = get_model("lagged")
    theta = [150.0, 21000.0, 0.2, 0.3, 8000.0, -40000.0, 2 * 0.7 / 200.0, 0.7]
    fast = made_by(model, theta, load_case_runs, noise_N=300.0, seed=12)
    rep = fit_runs(fast, FitOptions(model="lagged", compare=(), cross_validate=False,
                                    particles=20, iterations=40, restarts=2))
    lc = rep.load_cases[0]
    delay = lc.derived["wn"]
    assert lc.pso.log_scaled
    for text in (render_markdown(rep), render_markdown(FitReport.from_dict(rep.to_dict()))):
        coefficients = text.index("### Coefficients")
        derived = text.index("### Derived quantities")
        assert coefficients < derived < text.index("### Correlations")
        ((name, value, rel, unit, meaning),) = _table_rows(text, "quantity")
        assert name == "wn" and unit == "rad/s" and meaning == delay["description"]
        assert value == f"{delay['value']:.6g} ± {delay['std_error']:.3g}"
        assert rel == f"{delay['std_error'] / delay['value'] * 100:.3g} %"
        pso = dict(_table_rows(text, "statistic"))["PSO"]
        assert pso.endswith(f"searched by their logarithm: {', '.join(lc.pso.log_scaled)}")
    page = render_html(rep)
    assert "<h3>Derived quantities</h3>" in page
    assert f"{delay['value']:.6g} ± {delay['std_error']:.3g}" in page
    assert "searched by their logarithm: zeta" in page
    # Nothing derived, nothing log-scaled: neither is mentioned.
    md = render_markdown(lsq_report([braking_run("BR20060", 20000, 60, seed=1),
                                     braking_run("BR20080", 20000, 80, seed=2)]))
    assert "Derived quantities" not in md and "logarithm" not in md


def test_write_report_with_plot_data_links_every_plot_and_draws_none(tmp_path, report, runs):
    from optim.plots import PLOT_DATA_FILE, plot_data, read_plot_names

    written = write_report(report, runs, tmp_path, plots=False, plot_data=True)
    assert sorted(written) == [PLOT_DATA_FILE, "report.html", "report.json", "report.md",
                               "runs.csv"]
    assert not (tmp_path / "plots").exists()
    names = read_plot_names(tmp_path / PLOT_DATA_FILE)
    assert names == plot_data(report, runs, analyze_runs(runs)).names
    linked = re.findall(r'src="plots/([^"]+)\.png"', (tmp_path / "report.html").read_text())
    assert sorted(linked) == sorted(names)
    md = (tmp_path / "report.md").read_text()
    assert sorted(re.findall(r"\]\(plots/([^)]+)\.png\)", md)) == sorted(names)


def test_write_report_draws_the_formats_asked_for(tmp_path, report, runs):
    pngs = write_report(report, runs[:2], tmp_path / "png", plots=("png",))
    assert {Path(k).suffix for k in pngs if k.startswith("plots/")} == {".png"}
    assert not list((tmp_path / "png" / "plots").glob("*.svg"))
    for bad, words in ((("gif",), "'gif'"), (("svg",), "include 'png'")):
        with pytest.raises(ValueError, match=words):
            write_report(report, runs[:2], tmp_path / "bad", plots=bad, embed_plots=True)
