"""The fit report as files: ``report.json``, ``report.md``, ``report.html``, ``runs.csv``, plots.

What a reader needs to judge a fit, in the spirit of lmfit's ``fit_report``: per load case the
fit statistics (cost, the least-squares oracle and the gap to it with the bound on the
oracle's rounding, PSO restarts and their spread, the parameters searched by their logarithm,
condition number), the coefficients with standard errors and units, the derived quantities
(the lag's natural frequency ``2 zeta / tau``) and what the runs identify where coefficients are
not, the correlations worth a look and plain-language identifiability warnings, leave-one-speed-out cross-validation
and the comparison with the other models; across load cases a Table-3-style table with the
thesis's columns (RMS model, RMS reference, the "percentage error") next to the honest waveform
metrics (RMSE, NRMSE, R^2, largest error); the load-transfer analysis; the inputs' checksums.

The report is a list of blocks (:mod:`optim.document`, which renders them as Markdown and HTML);
the load-transfer section comes from :mod:`optim.analysis_report`; one load case's part is
:func:`load_case_blocks` (or :func:`fit_report`, as text). Plots are linked relatively
(``plots/<name>.png``) or embedded as data URIs; :func:`write_report` draws them at once (the
command line) or writes what they are drawn from, ``plot-data.npz``, for a server to draw each
when it is first asked for (:func:`optim.plots.draw_plot`).
"""

from __future__ import annotations

import base64
import io
import json
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from model import csvsafe
from model.hitch.across_payload import SLOPE_SUFFIX, AcrossPayloadModel
from model.run import Run
from optim import plots as plotting
from optim.analysis import LoadTransferAnalysis, analyze_runs
from optim.analysis_report import analysis_blocks
from optim.document import (
    Block,
    Bullets,
    Heading,
    Image,
    Paragraph,
    Table,
    blocks_to_html,
    blocks_to_markdown,
    fmt_finite,
    fmt_fix,
    fmt_g,
    fmt_payload,
    fmt_pct,
    fmt_sci,
    fmt_speed,
)
from optim.result import AcrossPayloadFit, FitReport, LoadCaseFit, ModelComparison
from optim.timings import STAGES as TIMING_STAGES

__all__ = [
    "across_payload_blocks",
    "closed_loop_blocks",
    "closed_loop_text",
    "across_payload_text",
    "fit_report",
    "load_case_blocks",
    "per_run_csv",
    "render_html",
    "render_markdown",
    "report_blocks",
    "table3_rows",
    "table3_text",
    "write_report",
]

CORRELATION_SHOWN = 0.1
"""Correlations smaller in magnitude are not listed (lmfit's default)."""

CORRELATION_UNIDENTIFIABLE = 0.99
"""From this |correlation| on a pair is flagged as not separately identifiable."""

CLOSED_LOOP_CSV_KEYS = ("fx_nrmse_pct", "speed_rmse_mps", "stop_distance_error_m", "stable",
                        "reason", "unstable_at_s")
"""The per-run closed-loop scores in ``runs.csv`` (last, as ``closed_loop_<key>``; empty for a
run not looped)."""

PER_RUN_CSV_COLUMNS = (
    "payload_kg", "run", "speed_kmh", "model", "rms_model_N", "rms_reference_N", "rms_error_pct",
    "rmse_N", "nrmse_pct", "r2", "max_abs_error_N", "n_samples", "weight", "cv_nrmse_pct",
    "cv_rms_error_pct",
)
"""Leading columns of ``runs.csv``; each compared model adds ``<model>_nrmse_pct`` and
``<model>_rms_error_pct``. ``cv_*`` score the run when it was held out of its load case's fit."""


# -- tables ---------------------------------------------------------------------------------

TABLE3_HEADERS = ("case", "RMS model (N)", "RMS reference (N)", "thesis % error", "RMSE (N)",
                  "NRMSE (%)", "R^2", "max |error| (N)")


def table3_rows(report: FitReport) -> list[tuple[str, ...]]:
    """Rows of the Table-3-style table, one per run, load cases in order."""
    rows = []
    for lc in report.load_cases:
        for m in lc.per_run:
            rows.append((
                f"{fmt_payload(lc.payload_kg)}, {fmt_speed(m.speed_kmh)} ({m.name})",
                fmt_sci(m.rms_model_N), fmt_sci(m.rms_reference_N), fmt_pct(m.rms_error_pct),
                fmt_sci(m.rmse_N), fmt_fix(m.nrmse_pct), fmt_fix(m.r2, 4), fmt_sci(m.max_abs_error_N),
            ))
    return rows


def _mean(values) -> float | None:
    vals = [v for v in values if fmt_finite(v)]
    return sum(vals) / len(vals) if vals else None


def table3_text(report: FitReport) -> str:
    """The Table-3-style table as fixed-width text (what ``hitchfit fit`` prints).

    The thesis's "percentage error" is ``|RMS_model - RMS_ref| / RMS_model x 100``: it compares
    magnitudes only, so it is shown next to the waveform metrics of the residual.
    """
    rows = table3_rows(report)
    metrics = [m for lc in report.load_cases for m in lc.per_run]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
              for i, h in enumerate(TABLE3_HEADERS)]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True)))

    out = [f"hitch model {report.model!r}: RMS of F_xh per run (Table 3 of the thesis, plus "
           "waveform metrics of the residual)",
           line(TABLE3_HEADERS), "  ".join("-" * w for w in widths)]
    out += [line(r) for r in rows]
    if metrics:
        out.append("  ".join("-" * w for w in widths))
        out.append(
            f"mean over {len(metrics)} runs: thesis % error "
            f"{fmt_pct(_mean(m.rms_error_pct for m in metrics))}, "
            f"NRMSE {fmt_fix(_mean(m.nrmse_pct for m in metrics))} %, "
            f"R^2 {fmt_fix(_mean(m.r2 for m in metrics), 4)}")
    for comp in report.comparison:
        for other, pct in comp.improvement_pct.items():
            out.append(f"{fmt_payload(comp.payload_kg)}: {report.model} vs {other}: cost "
                       f"{fmt_sci(comp.cost_rms_N.get(report.model))} N vs "
                       f"{fmt_sci(comp.cost_rms_N.get(other))} N ({_signed_pct(pct)} lower)")
    return "\n".join(out) + "\n"


def _signed_pct(x: Any) -> str:
    return f"{x:+.2f} %" if fmt_finite(x) else "n/a"


def _cv_by_run(lc: LoadCaseFit) -> dict[str, Any]:
    """Run name -> its cross-validation fold (a fold holding out several runs names them
    joined by ``", "`` or ``"+"``)."""
    out = {}
    for fold in lc.cross_validation:
        for name in [fold.held_out, *fold.held_out.replace("+", ",").split(",")]:
            out.setdefault(name.strip(), fold)
    return out


def per_run_csv(report: FitReport) -> str:
    """The per-run table as CSV (one row per run, full precision, empty where not available)."""
    comparisons = {c.payload_kg: c for c in report.comparison}
    others: list[str] = []
    for c in report.comparison:
        others += [m for m in c.nrmse_pct if m != report.model and m not in others]
    headers = list(PER_RUN_CSV_COLUMNS)
    for m in others:
        headers += [f"{m}_nrmse_pct", f"{m}_rms_error_pct"]
    headers += [f"closed_loop_{k}" for k in CLOSED_LOOP_CSV_KEYS]
    buf = io.StringIO()
    writer = csvsafe.writer(buf)  # a run name may look like a formula to a spreadsheet
    writer.writerow(headers)

    def num(x):
        return repr(float(x)) if fmt_finite(x) else ""

    for lc in report.load_cases:
        cv = _cv_by_run(lc)
        comp = comparisons.get(lc.payload_kg)
        for m in lc.per_run:
            fold = cv.get(m.name)
            row = [num(lc.payload_kg), m.name, num(m.speed_kmh), lc.model, num(m.rms_model_N),
                   num(m.rms_reference_N), num(m.rms_error_pct), num(m.rmse_N), num(m.nrmse_pct),
                   num(m.r2), num(m.max_abs_error_N), str(m.n_samples), num(m.weight),
                   num(fold.nrmse_pct if fold else None), num(fold.rms_error_pct if fold else None)]
            for other in others:
                row += [num(comp.nrmse_pct.get(other, {}).get(m.name) if comp else None),
                        num(comp.rms_error_pct.get(other, {}).get(m.name) if comp else None)]
            loop = m.closed_loop or {}
            row += [("" if loop.get(k) is None else str(loop[k]).lower()) if k in ("stable", "reason")
                    else num(loop.get(k)) for k in CLOSED_LOOP_CSV_KEYS]
            writer.writerow(row)
    return buf.getvalue()


# -- report content -------------------------------------------------------------------------

def _parameter_descriptions(lc: LoadCaseFit) -> dict[str, str]:
    try:
        from model.hitch import get_model

        model = get_model(lc.model, **dict(lc.model_options or {}))
        if lc.payload_kg is None and any(n.endswith(SLOPE_SUFFIX) for n in lc.parameters):
            model = AcrossPayloadModel(model)  # the lines of a model across payloads
    except Exception:  # noqa: BLE001 - a report from another version must still render
        return {}
    return {p.name: p.description for p in model.parameters}


def _correlations(lc: LoadCaseFit) -> list[tuple[str, str, float]]:
    pairs, seen = [], set()
    for a, row in lc.correlation.items():
        for b, r in row.items():
            if a == b or (b, a) in seen or not fmt_finite(r):
                continue
            seen.add((a, b))
            if abs(r) >= CORRELATION_SHOWN:
                pairs.append((a, b, float(r)))
    return sorted(pairs, key=lambda p: -abs(p[2]))


def _settings_text(settings: Mapping[str, Any]) -> str:
    keep = ("particles", "iterations", "restarts", "seed", "window_s", "compare", "bounds",
            "fixed", "weights", "method", "polish", "cross_validate", "time_budget_s", "single_group")
    items = [(k, settings[k]) for k in keep if k in settings and settings[k] not in ({}, None, [])]
    return "; ".join(f"{k} = {json.dumps(v, sort_keys=True)}" for k, v in items)


def _fit_statistics(lc: LoadCaseFit) -> Table:
    pso = lc.pso
    rows = [("cost: RMS residual at the reported coefficients", f"{fmt_sci(lc.cost_rms_N, 7)} N")]
    if lc.oracle_cost_rms_N is not None:
        rows.append(("least-squares optimum (oracle)", f"{fmt_sci(lc.oracle_cost_rms_N, 7)} N"))
        rows.append(("reported cost above the oracle", _oracle_gap_text(lc)))
        if fmt_finite(lc.pso_cost_rms_N) and fmt_finite(lc.oracle_cost_rms_N) and lc.oracle_cost_rms_N > 0:
            gap = (lc.pso_cost_rms_N - lc.oracle_cost_rms_N) / lc.oracle_cost_rms_N * 100
            rows.append(("PSO alone (before polish) above the oracle", f"{fmt_g(gap, 3)} %"))
    else:
        rows.append(("least-squares optimum (oracle)", "none: the model is nonlinear in its "
                     "parameters"))
    if lc.pso_cost_rms_N is not None:
        rows.append(("PSO best before polish", f"{fmt_sci(lc.pso_cost_rms_N, 7)} N"))
    if lc.polish is not None:
        p = lc.polish
        # The message says which polish ran (a linear least-squares solve, Gauss-Newton on the
        # exact residual, or the lag's variable projection with its error against the exact cost).
        rows.append(("polish from the PSO best",
                     f"{'accepted' if p.accepted else 'rejected'}, {p.nfev} evaluations, "
                     f"{fmt_sci(p.cost_before_rms_N, 7)} -> {fmt_sci(p.cost_after_rms_N, 7)} N"
                     + (f"; {p.message}" if p.message else "")))
    rows.append(("PSO", f"{pso.particles} particles, {pso.restarts} restarts, "
                 f"{pso.iterations_run} iterations in all, seed {pso.seed}"
                 + (f", {pso.mode}" if pso.mode else "")
                 + (f"; searched by their logarithm: {', '.join(pso.log_scaled)}"
                    if pso.log_scaled else "")))
    if pso.best_costs:
        rows.append(("best cost per restart",
                     ", ".join(fmt_sci(c) for c in pso.best_costs) + " N"
                     + f" (spread {fmt_sci(pso.spread_cost_rms_N)} N)"))
    if pso.stop_reasons:
        its = pso.iterations_per_restart or [None] * len(pso.stop_reasons)
        rows.append(("restarts stopped by", ", ".join(
            f"{s} ({i} it.)" if i is not None else s for s, i in zip(pso.stop_reasons, its, strict=False))))
    for n in lc.nested or []:
        if n.get("cost_rms_N") is None:
            text = f"not in this fit's space: {n.get('excluded')}"
        else:
            text = (f"{fmt_sci(n['cost_rms_N'], 7)} N at its optimum; this fit is "
                    f"{fmt_sci(n.get('cost_below_N'), 3)} N below it")
        rows.append((f"contains {n.get('model')} ({n.get('where')})", text))
    if lc.certificate:
        rows.append(("certificate of the nonlinear search", str(lc.certificate.get("statement"))))
    rows.append(("condition number of the scaled Jacobian", fmt_sci(lc.condition_number, 3)))
    rows.append(("samples fitted", str(lc.n_samples)))
    rows.append(("time", f"{lc.elapsed_s:.2f} s"))
    return Table(("statistic", "value"), tuple(rows), "ll")


def _oracle_gap_text(lc: LoadCaseFit) -> str:
    """The gap to the oracle, with the bound on the rounding of the oracle's cost next to it
    (a gap inside that bound is no gap: the two costs are equal to working precision)."""
    text = f"{fmt_g(lc.oracle_gap_pct, 3)} %"
    rounding, oracle = lc.oracle_rounding_rms_N, lc.oracle_cost_rms_N
    if not fmt_finite(rounding):
        return text
    text += f" (the oracle's cost is exact to ± {fmt_sci(rounding, 3)} N"
    if fmt_finite(oracle) and oracle > 0:
        rounding_pct = rounding / oracle * 100
        text += f" = {fmt_g(rounding_pct, 3)} %"
        if fmt_finite(lc.oracle_gap_pct) and abs(lc.oracle_gap_pct) <= rounding_pct:
            text += "; the gap is within it, the costs are equal"
    return text + ")"


def _derived(lc: LoadCaseFit) -> Table:
    """Derived quantities and identifiable combinations (e.g. the lag's ``wn = 2 zeta / tau``)."""
    rows = []
    for name, d in lc.derived.items():
        value, se = d.get("value"), d.get("std_error")
        rel = (f"{abs(se / value) * 100:.3g} %" if fmt_finite(se) and fmt_finite(value) and value != 0
               else "n/a")
        rows.append((name, f"{fmt_g(value, 6)} ± {fmt_g(se, 3)}", rel, str(d.get("unit", "")),
                     str(d.get("description", ""))))
    return Table(("quantity", "value ± std. error", "rel. error", "unit", "meaning"),
                 tuple(rows), "lrrll")


def _coefficients(lc: LoadCaseFit) -> Table:
    desc = _parameter_descriptions(lc)
    oracle = lc.oracle_parameters or {}
    rows = []
    for name, value in lc.parameters.items():
        se = lc.std_errors.get(name)
        fixed = name in (lc.fixed or {})
        rel = (f"{abs(se / value) * 100:.3g} %" if fmt_finite(se) and fmt_finite(value) and value != 0
               else "n/a")
        bounds = lc.bounds.get(name)
        rows.append((
            name, fmt_g(value, 6), "fixed" if fixed else fmt_g(se, 3), "" if fixed else rel,
            lc.units.get(name, ""), fmt_g(oracle.get(name), 6) if oracle else "",
            f"[{fmt_g(bounds[0], 3)}, {fmt_g(bounds[1], 3)}]" if bounds else "", desc.get(name, ""),
        ))
    headers = ("parameter", "value", "std. error", "rel. error", "unit", "least squares",
               "search bounds", "meaning")
    return Table(headers, tuple(rows), "lrrrlrll")


def _table3(report: FitReport) -> Table:
    return Table(TABLE3_HEADERS, tuple(table3_rows(report)), "lrrrrrrr")


def _comparison_table(report: FitReport) -> Table | None:
    models: list[str] = []
    for c in report.comparison:
        models += [m for m in c.cost_rms_N if m not in models]
    if not models:
        return None
    others = [m for m in models if m != report.model]
    headers = ("load case", *[f"cost {m} (N)" for m in models],
               *[f"{report.model} lower than {m}" for m in others])
    rows = []
    for c in report.comparison:
        rows.append((fmt_payload(c.payload_kg), *[fmt_sci(c.cost_rms_N.get(m)) for m in models],
                     *[_signed_pct(c.improvement_pct.get(m)) for m in others]))
    return Table(headers, tuple(rows), "l" + "r" * (len(headers) - 1))


def _comparison_runs_table(lc: LoadCaseFit, comp: ModelComparison) -> Table | None:
    models = [m for m in comp.nrmse_pct if comp.nrmse_pct[m]]
    if not models:
        return None
    headers = ("run", *[f"NRMSE {m} (%)" for m in models], *[f"thesis % error {m}" for m in models])
    rows = []
    for name in lc.runs:
        rows.append((name, *[fmt_fix(comp.nrmse_pct[m].get(name)) for m in models],
                     *[fmt_pct(comp.rms_error_pct.get(m, {}).get(name)) for m in models]))
    return Table(headers, tuple(rows), "l" + "r" * (len(headers) - 1))


def _cross_validation(lc: LoadCaseFit) -> Table:
    rows = tuple((f.held_out, fmt_speed(f.speed_kmh), fmt_fix(f.nrmse_pct), fmt_sci(f.rmse_N), fmt_fix(f.r2, 4),
                  fmt_pct(f.rms_error_pct)) for f in lc.cross_validation)
    return Table(("held out", "speed", "NRMSE (%)", "RMSE (N)", "R^2", "thesis % error"), rows,
                 "llrrrr")


def _loop_cell(d: Mapping[str, Any] | None, key: str, spec: str) -> str:
    if d is None:
        return "n/a"
    if not d.get("stable"):
        return "unstable"
    v = d.get(key)
    return "n/a" if v is None else format(v, spec)


def _summary_cell(sm: Mapping[str, Any] | None, key: str, spec: str) -> str:
    v = None if sm is None else sm.get(key)
    return "n/a" if v is None else format(v, spec)


def closed_loop_blocks(lc: LoadCaseFit, comp: ModelComparison | None = None, *,
                       level: int = 3) -> list[Block]:
    """The closed-loop section of one load case: how the fitted coefficients (and the compared
    models') behave when the model replaces the semitrailer (``docs/closed-loop.md``), and the
    output-error fit when there is one."""
    cl = lc.closed_loop
    blocks: list[Block] = []
    if cl is None and lc.output_error is None:
        return blocks
    blocks.append(Heading(level, "Closed loop"))
    if cl is not None:
        if not cl.get("available"):
            blocks.append(Paragraph(f"Closed loop of {lc.model} not available: {cl.get('reason')}."))
        else:
            blocks.append(Paragraph(
                f"The fitted model in place of the semitrailer, mode {cl.get('mode')}: the "
                "tractor driven by its recorded tyre forces and the model's coupling force, "
                "simulated and compared with the record. Stopping-distance errors are loop minus "
                "record, from brake onset (n/a: the loop or the record does not stop)."))
            rows = []
            for p in lc.per_run:
                d = p.closed_loop
                why = "" if d is None else (
                    "" if d.get("stable") else f"{d.get('reason')}" + (
                        f" at {d['unstable_at_s']:.3g} s" if d.get("unstable_at_s") is not None
                        else ""))
                if d is None:
                    why = cl.get("without_inputs", {}).get(p.name, "not looped")
                rows.append((p.name, _loop_cell(d, "fx_nrmse_pct", ".2f"),
                             _loop_cell(d, "speed_rmse_mps", ".3f"),
                             _loop_cell(d, "stop_distance_error_m", "+.2f"), why))
            blocks.append(Table(("run", "F_xh NRMSE (%)", "speed RMSE (m/s)",
                                 "stop distance error (m)", "unstable / not looped"),
                                tuple(rows), "lrrrl"))
    if comp is not None and comp.closed_loop:
        rows = []
        for name, d in comp.closed_loop.items():
            sm = d.get("summary")
            rows.append((name, "yes" if d.get("available") else f"no: {d.get('reason')}",
                         _summary_cell(sm, "stable", "d") + " / " + _summary_cell(sm, "runs", "d"),
                         _summary_cell(sm, "fx_nrmse_pct_mean", ".2f"),
                         _summary_cell(sm, "speed_rmse_mps_mean", ".3f"),
                         _summary_cell(sm, "stop_distance_error_m_max_abs", ".2f")))
        blocks += [Paragraph("Per model, over the load case's looped runs (means; the largest "
                             "absolute stopping-distance error):"),
                   Table(("model", "available", "stable / runs", "mean F_xh NRMSE (%)",
                          "mean speed RMSE (m/s)", "max |stop error| (m)"), tuple(rows),
                         "llrrrr")]
    oe = lc.output_error
    if oe is not None:
        blocks.append(Heading(level + 1, "Output-error fit"))
        if not oe.get("available"):
            blocks.append(Paragraph(f"Not possible: {oe.get('reason')}; the coefficients are "
                                    "the equation-error ones."))
        else:
            rejected = ", ".join(f"{k}: {v}" for k, v in (oe.get("rejected") or {}).items())
            blocks.append(Paragraph(
                "A swarm over the coefficients on the closed-loop cost (RMS of F_xh in the loop"
                + (f", plus {oe.get('speed_weight_N_per_mps'):g} N per m/s of speed error"
                   if oe.get("speed_weight_N_per_mps") else "")
                + "), seeded with the equation-error optimum. The coefficients above are "
                + ("its best." if oe.get("improved") else
                   "the equation-error ones: the swarm did not beat them in the loop.")))
            blocks.append(Table(("", "value"), (
                ("closed-loop cost, equation-error coefficients (N)",
                 fmt_sci(oe.get("cost_equation_error"))),
                ("closed-loop cost, reported coefficients (N)", fmt_sci(oe.get("cost_output_error"))),
                ("improvement in the loop (%)", fmt_pct(oe.get("improvement_pct"))),
                ("open-loop cost, equation-error coefficients (N)",
                 fmt_sci(oe.get("equation_error_cost_rms_N"))),
                ("open-loop cost, reported coefficients (N)", fmt_sci(lc.cost_rms_N)),
                ("iterations / particle evaluations",
                 f"{oe.get('iterations')} / {oe.get('evaluations')}"),
                ("rejected (unstable loop)", rejected or "none"),
            ), "lr"))
    return blocks


def load_case_blocks(lc: LoadCaseFit, comp: ModelComparison | None = None, *, level: int = 2,
                     plots: Mapping[str, str] | None = None) -> list[Block]:
    """The report of one load case, in the manner of lmfit's ``fit_report``: its warnings, fit
    statistics, coefficients with standard errors and units, derived quantities, correlations,
    cross-validation, the compared models per run and its plots (those in ``plots``).

    Usable on its own, e.g. ``blocks_to_markdown(load_case_blocks(report.load_cases[0]))`` or
    :func:`fit_report`; ``comp`` is the load case's entry of ``FitReport.comparison``.
    """
    plots = plots or {}
    blocks: list[Block] = []
    blocks.append(Heading(level, f"Load case {fmt_payload(lc.payload_kg)}: {', '.join(lc.runs)}"))
    if lc.warnings:
        blocks.append(Bullets(tuple(lc.warnings), kind="warning"))
    blocks += [Heading(level + 1, "Fit statistics"), _fit_statistics(lc),
               Heading(level + 1, "Coefficients"), _coefficients(lc)]
    if lc.derived:
        blocks += [Heading(level + 1, "Derived quantities"),
                   Paragraph("Combinations of the coefficients that the runs determine even "
                             "where the coefficients themselves are not separately "
                             "identifiable (standard errors by the delta method)."),
                   _derived(lc)]
    pairs = _correlations(lc)
    blocks.append(Heading(level + 1, "Correlations"))
    if pairs:
        blocks.append(Paragraph(f"Parameter correlations with |r| >= {CORRELATION_SHOWN:g} "
                                "(from the Jacobian of the polish), largest first."))
        blocks.append(Table(("parameters", "correlation", ""), tuple(
            (f"{a}, {b}", f"{r:+.4f}",
             "not separately identifiable" if abs(r) >= CORRELATION_UNIDENTIFIABLE else "")
            for a, b, r in pairs), "lrl"))
    else:
        blocks.append(Paragraph(
            "No correlations available." if not lc.correlation else
            f"All parameter correlations are below {CORRELATION_SHOWN:g} in magnitude."))
    if lc.cross_validation:
        blocks += [Heading(level + 1, "Leave-one-speed-out cross-validation"),
                   Paragraph("Each fold fits the load case without the held-out speed and "
                             "scores the held-out run with those coefficients."),
                   _cross_validation(lc)]
    if comp is not None:
        t = _comparison_runs_table(lc, comp)
        if t is not None:
            blocks += [Heading(level + 1, "Models compared per run"), t]
    blocks += closed_loop_blocks(lc, comp, level=level + 1)
    images = []
    for name in lc.runs:
        plot = plotting.fit_plot_name(name)
        if plot in plots:
            images.append(Image(plot, plots[plot], f"measured and fitted F_xh of {name}"))
    conv = plotting.convergence_plot_name(lc.payload_kg)
    if conv in plots:
        images.append(Image(conv, plots[conv], f"PSO convergence, {fmt_payload(lc.payload_kg)}"))
    loop = plotting.closed_loop_plot_name(lc.payload_kg)
    if loop in plots:
        images.append(Image(loop, plots[loop], "measured and closed-loop F_xh and speed, "
                            f"{fmt_payload(lc.payload_kg)}"))
    if images:
        blocks += [Heading(level + 1, "Plots"), *images]
    return blocks


def closed_loop_text(report: FitReport) -> str:
    """One line per load case on the fitted model in the closed loop (and the output-error
    fit's costs), for the command line; empty when the report has no closed loop."""
    lines = []
    for lc in report.load_cases:
        cl, oe = lc.closed_loop, lc.output_error
        if cl is None and oe is None:
            continue
        where = fmt_payload(lc.payload_kg) if lc.payload_kg is not None else "all runs"
        if cl is not None and not cl.get("available"):
            text = f"not available: {cl.get('reason')}"
        elif cl is not None:
            sm = cl.get("summary") or {}
            text = (f"stable {sm.get('stable')}/{sm.get('runs')} runs, mean F_xh NRMSE "
                    f"{_summary_cell(sm, 'fx_nrmse_pct_mean', '.2f')} %, mean speed RMSE "
                    f"{_summary_cell(sm, 'speed_rmse_mps_mean', '.3f')} m/s, max |stop error| "
                    f"{_summary_cell(sm, 'stop_distance_error_m_max_abs', '.2f')} m")
        else:
            text = "off"
        if oe is not None and oe.get("available"):
            text += (f"; output-error cost {fmt_sci(oe.get('cost_output_error'))} N against "
                     f"{fmt_sci(oe.get('cost_equation_error'))} N equation-error"
                     + ("" if oe.get("improved") else " (equation-error kept)"))
        elif oe is not None:
            text += f"; output-error fit not possible: {oe.get('reason')}"
        lines.append(f"closed loop {where}: {text}")
    return "".join(f"{line}\n" for line in lines)


def fit_report(lc: LoadCaseFit, comp: ModelComparison | None = None) -> str:
    """One load case's report as Markdown text (see :func:`load_case_blocks`)."""
    return blocks_to_markdown(load_case_blocks(lc, comp, level=1))


def across_payload_text(report: FitReport) -> str:
    """The model across payloads in a few lines for a terminal ('' without one)."""
    ap = report.across_payload
    if ap is None:
        return ""
    lines = [f"one model across payloads ({', '.join(f'{p / 1e3:g} t' for p in ap.payloads_kg)}): "
             f"cost {fmt_sci(ap.fit.cost_rms_N)} N"]
    for c in ap.comparison:
        lines.append(
            f"  {fmt_payload(c['payload_kg'])}: NRMSE {fmt_fix(c['across_payload_nrmse_pct'])} % "
            f"fitted, {fmt_fix(c['leave_one_payload_out_nrmse_pct'])} % with the payload left "
            f"out (own fit {fmt_fix(c['per_load_case_nrmse_pct'])} %)")
    lines += [f"  warning: {w}" for w in ap.warnings]
    return "\n".join(lines) + "\n"


def across_payload_blocks(ap: AcrossPayloadFit, *, level: int = 2) -> list[Block]:
    """The model across payloads: its lines, their fit, leave-one-payload-out, and how it
    compares with the per-load-case fits."""
    fit = ap.fit
    masses = ", ".join(f"{p:g} kg ({m:g} kg)" for p, m in zip(ap.payloads_kg,
                                                               ap.semitrailer_masses_kg, strict=True))
    blocks: list[Block] = [
        Heading(level, "One model across payloads"),
        Paragraph(
            "Every coefficient of the model as a line in the semitrailer mass m2 (tare "
            f"{ap.trailer_tare_kg:g} kg + payload): theta(m2) = theta_0 + theta_m2 * m2, fitted "
            f"jointly over every load case's runs; payloads (semitrailer masses): {masses}. "
            f"Cost (RMS residual) {fmt_sci(fit.cost_rms_N)} N over {fit.n_samples} samples."),
    ]
    notes = [*ap.warnings, *fit.warnings]
    if notes:
        blocks.append(Bullets(tuple(notes), kind="warning"))
    blocks.append(_coefficients(fit))
    if ap.leave_one_payload_out:
        blocks += [
            Heading(level + 1, "Leave one payload out"),
            Paragraph("Fitted without each payload in turn and scored on the payload left out: "
                      "how well the lines predict a load that was not simulated."),
            Table(("held out", "semitrailer mass", "NRMSE (%)", "RMSE (N)", "runs"),
                  tuple((fmt_payload(f.payload_kg), f"{f.semitrailer_mass_kg:g} kg",
                         fmt_fix(f.nrmse_pct), fmt_sci(f.rmse_N),
                         ", ".join(p.name for p in f.per_run))
                        for f in ap.leave_one_payload_out), "lrrrl"),
        ]
    if ap.comparison:
        blocks += [
            Heading(level + 1, "Against the per-load-case fits"),
            Paragraph("NRMSE (%) per payload, over its runs: the lines with the payload left out "
                      "and fitted on it, beside the payload's own fit and its leave-one-speed-out "
                      "cross-validation."),
            Table(("payload", "lines, payload left out", "lines, fitted", "own fit",
                   "own fit, speed left out"),
                  tuple((fmt_payload(c["payload_kg"]),
                         fmt_fix(c["leave_one_payload_out_nrmse_pct"]),
                         fmt_fix(c["across_payload_nrmse_pct"]),
                         fmt_fix(c["per_load_case_nrmse_pct"]),
                         fmt_fix(c["per_load_case_cv_nrmse_pct"])) for c in ap.comparison),
                  "lrrrr"),
        ]
    return blocks


def report_blocks(report: FitReport, *, analysis: LoadTransferAnalysis | Mapping | None = None,
                  plots: Mapping[str, str] | None = None) -> list[Block]:
    """Everything of the report as blocks (see the module docstring)."""
    plots = plots or {}
    comparisons = {c.payload_kg: c for c in report.comparison}
    n_runs = sum(len(lc.runs) for lc in report.load_cases)
    blocks: list[Block] = [
        Heading(1, f"hitchfit report: model {report.model!r}"),
        Paragraph(
            f"{n_runs} runs in {len(report.load_cases)} load case(s), fitted by particle swarm "
            f"optimisation with a least-squares polish, in {report.elapsed_s:.1f} s. "
            f"hitchfit {report.version or '?'}"
            + ("".join(f", {k} {v}" for k, v in report.software.items() if k != "hitchfit"))
            + "."),
    ]
    settings = _settings_text(report.settings)
    if settings:
        blocks.append(Paragraph(f"Settings: {settings}."))
    if report.model_options:
        blocks.append(Paragraph(f"Model options: {json.dumps(report.model_options, sort_keys=True)}."))
    if report.warnings:
        blocks.append(Bullets(tuple(report.warnings), kind="warning"))

    blocks += [
        Heading(2, "Fit quality per run (Table 3 of the thesis, and honest metrics)"),
        Paragraph(
            "RMS model / RMS reference: RMS of the fitted and of the measured F_xh over the fitted "
            "window. Thesis % error: the thesis's metric |RMS model - RMS reference| / RMS model "
            "x 100; it compares magnitudes only (two signals with equal RMS but different shapes "
            "score 0 %), so judge the fit by the waveform metrics of the residual: RMSE, NRMSE "
            "(RMSE as % of the reference RMS), R^2 and the largest absolute error."),
        _table3(report),
    ]
    comp_table = _comparison_table(report)
    if comp_table is not None:
        blocks += [Heading(2, "Model comparison"),
                   Paragraph("Cost (RMS residual) of each model fitted to the same runs; the last "
                             "columns say how much lower the primary model's cost is (what "
                             "its extra terms buy over a model it extends)."),
                   comp_table]
    if report.model_choice:
        mc = report.model_choice
        blocks += [Heading(2, "Model choice on held-out data"),
                   Paragraph(
                       "Each model is fitted leaving one speed out and scored on the runs it did "
                       "not see (RMS error, N); the in-sample cost always favours more "
                       "parameters, the held-out error does not. Pairs: mean difference of the "
                       "held-out errors across folds (the model with more parameters minus the "
                       "other) and its standard error; extra parameters pay for themselves only "
                       f"when they lower it by more than two standard errors. {mc['statement']}."),
                   Table(("model", "free parameters", "mean held-out RMSE", "folds"),
                         tuple((str(r["model"]), str(r["n_params"]),
                                f"{fmt_sci(r['mean_held_out_rmse_N'], 5)} N", str(r["folds"]))
                               for r in mc.get("ranking", [])), "lrrr"),
                   Bullets(tuple(str(p["verdict"]) for p in mc.get("pairs", [])))]
    if plotting.COEFFICIENTS in plots:
        blocks += [Heading(2, "Coefficients against payload"),
                   Image(plotting.COEFFICIENTS, plots[plotting.COEFFICIENTS],
                         "fitted coefficients against payload with standard errors")]

    for lc in report.load_cases:
        blocks += load_case_blocks(lc, comparisons.get(lc.payload_kg), plots=plots)

    if report.across_payload is not None:
        blocks += across_payload_blocks(report.across_payload)

    if analysis is not None:
        blocks += analysis_blocks(analysis, level=2, plots=plots)

    blocks += _timing_blocks(report)

    if report.inputs or report.input_sha256:
        blocks.append(Heading(2, "Inputs"))
        inputs = report.inputs or [{"name": k, "sha256": v} for k, v in report.input_sha256.items()]
        blocks.append(Table(
            ("run", "file", "format", "payload", "speed", "samples", "sha256"),
            tuple((str(i.get("name", "")), str(i.get("source", "")), str(i.get("format", "")),
                   fmt_payload(i.get("payload_kg")) if i.get("payload_kg") is not None else "n/a",
                   fmt_speed(i.get("speed_kmh")), str(i.get("n_samples", "")), str(i.get("sha256", "")))
                  for i in inputs), "lllrrrl"))
    return blocks


TIMING_LABELS = {
    "reading": "reading the run files", "statistics": "per-run statistics (samples)",
    "swarms": "particle swarms", "polish": "polish, oracle, standard errors",
    "metrics": "per-run scores (samples)", "cross_validation": "cross-validation (rest)",
    "comparison": "compared models (rest)", "closed_loop": "closed loop",
    "output_error": "output-error fit (closed-loop swarm)", "writing": "plots and analysis",
    "other": "other", "total": "total",
}
"""What each stage of :mod:`optim.timings` is called in the report's table."""


def _timing_blocks(report: FitReport) -> list[Block]:
    """The "Where the time went" table: seconds per stage for the whole job and per load case."""
    t = report.timings
    if not t:
        return []
    stages = [k for k in (*TIMING_STAGES, "other", "total") if k in t]
    stages += [k for k in t if k not in stages]
    total = t.get("total") or 0.0
    cases = report.load_cases if len(report.load_cases) <= 10 else []
    headers = ("stage", "seconds", "share", *(fmt_payload(lc.payload_kg)
                                              if lc.payload_kg is not None else "all runs"
                                              for lc in cases))
    rows = tuple(
        (TIMING_LABELS.get(k, k), f"{t[k]:.3f}",
         f"{t[k] / total * 100:.1f} %" if total > 0 and k != "total" else "",
         *(f"{lc.timings[k]:.3f}" if k in lc.timings else "" for lc in cases))
        for k in stages)
    return [Heading(2, "Where the time went"),
            Paragraph("Wall seconds per stage, each second counted once: a stage leaves out the "
                      "stages inside it (the swarms of the cross-validation folds are under "
                      "particle swarms). Only reading and the statistics touch every sample "
                      "of a linear model."),
            Table(headers, rows, "lrr" + "r" * len(cases))]


def render_markdown(report: FitReport, *, analysis: LoadTransferAnalysis | Mapping | None = None,
                    plots: Mapping[str, str] | None = None) -> str:
    """The report as Markdown.

    Parameters
    ----------
    analysis
        The load-transfer analysis of the same runs (object or ``to_dict()``), or ``None`` to
        leave that section out.
    plots
        Plot name (see :mod:`optim.plots`) -> image source (relative path or data URI).
    """
    return blocks_to_markdown(report_blocks(report, analysis=analysis, plots=plots))


def render_html(report: FitReport, *, analysis: LoadTransferAnalysis | Mapping | None = None,
                plots: Mapping[str, str] | None = None) -> str:
    """The report as one self-contained HTML page (parameters as :func:`render_markdown`)."""
    return blocks_to_html(report_blocks(report, analysis=analysis, plots=plots),
                          title=f"hitchfit report: {report.model}")


def _data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def write_report(
    report: FitReport,
    runs: Sequence[Run],
    out_dir: str | Path,
    *,
    plots: bool | Sequence[str] = True,
    analysis: LoadTransferAnalysis | None = None,
    embed_plots: bool = False,
    plot_data: bool = False,
) -> dict[str, Path]:
    """Write the report's files into ``out_dir``.

    Parameters
    ----------
    report
        The fit.
    runs
        The runs fitted (for the plots of measured vs fitted F_xh and the load-transfer
        analysis); may be empty, which leaves both out.
    plots
        The formats to draw every plot in now, as ``plots/<name>.<format>`` (names in
        :mod:`optim.plots`): ``("png",)``, ``("png", "svg")``, ``True`` for both, ``False`` or
        ``()`` for none.
    analysis
        A load-transfer analysis of ``runs`` already made; default: made here.
    embed_plots
        Put the PNGs into ``report.html`` as data URIs (a single file to mail around) rather than
        linking ``plots/<name>.png``; needs ``"png"`` in ``plots``.
    plot_data
        Also write ``plot-data.npz`` (:data:`optim.plots.PLOT_DATA_FILE`): everything the plots
        are drawn from, for :func:`optim.plots.draw_plot` to draw any of them later; the
        reports then link every plot (``plots/<name>.png``) whether drawn now or not.

    Returns
    -------
    dict
        ``"report.json"``, ``"report.md"``, ``"report.html"``, ``"runs.csv"``,
        ``"plot-data.npz"`` (with ``plot_data``) and ``"plots/<file>"`` -> path written.

    Notes
    -----
    ``report.json`` is :meth:`FitReport.to_dict` plus a ``"load_transfer"`` key holding the
    analysis's ``to_dict()`` (``FitReport.from_dict`` ignores it). The report's ``writing``
    timing is set here (:meth:`FitReport.set_timing`): the analysis and the plots, before the
    text files.
    """
    formats = tuple(plotting.PLOT_FORMATS if plots is True else () if plots is False else plots)
    unknown = [f for f in formats if f not in plotting.PLOT_FORMATS]
    if unknown:
        raise ValueError(f"unknown plot format(s) {', '.join(map(repr, unknown))}; expected "
                         f"{' or '.join(plotting.PLOT_FORMATS)}")
    if embed_plots and formats and "png" not in formats:
        raise ValueError("embed_plots embeds the PNGs: plots must include 'png'")
    t0 = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if analysis is None and runs:
        analysis = analyze_runs(runs)
    written: dict[str, Path] = {}
    data = plotting.plot_data(report, runs, analysis)
    drawn: dict[str, tuple[Path, ...]] = {}
    if formats:
        drawn = plotting.write_plots(data, out / "plots", formats)
        for paths in drawn.values():
            for path in paths:
                written[f"plots/{path.name}"] = path
    if plot_data:
        written[plotting.PLOT_DATA_FILE] = data.save(out / plotting.PLOT_DATA_FILE)
    # The reports link the PNGs: drawn now, or drawn from the plot data when asked for.
    link = "png" if plot_data or "png" in formats else "svg" if formats else None
    relative = {name: f"plots/{name}.{link}" for name in data.names} if link else {}

    # The files below are quick and written after the record is made: they are not in it.
    report.set_timing("writing", time.perf_counter() - t0)
    d = report.to_dict()
    if analysis is not None:
        d["load_transfer"] = analysis.to_dict()
    path = out / "report.json"
    path.write_text(json.dumps(d, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    written["report.json"] = path

    path = out / "report.md"
    path.write_text(render_markdown(report, analysis=analysis, plots=relative), encoding="utf-8")
    written["report.md"] = path

    html_plots = ({name: _data_uri(out / "plots" / f"{name}.png") for name in drawn}
                  if embed_plots else relative)
    path = out / "report.html"
    path.write_text(render_html(report, analysis=analysis, plots=html_plots), encoding="utf-8")
    written["report.html"] = path

    path = out / "runs.csv"
    path.write_text(per_run_csv(report), encoding="utf-8", newline="")
    written["runs.csv"] = path
    return written
