"""The fit report as files: ``report.json``, ``report.md``, ``report.html``, ``runs.csv``, plots.

What a reader needs to judge a fit, in the spirit of lmfit's ``fit_report``: per load case the
fit statistics (cost, the least-squares oracle and the gap to it with the bound on the
oracle's rounding, PSO restarts and their spread, the parameters searched by their logarithm,
condition number), the coefficients with standard errors and units, the derived quantities the
runs identify where coefficients are not (the lag's delay ``2 zeta / wn``), the correlations
worth a look and plain-language identifiability warnings, leave-one-speed-out cross-validation
and the comparison with the other models; across load cases a Table-3-style table with the
thesis's columns (RMS model, RMS reference, the "percentage error") next to the honest waveform
metrics (RMSE, NRMSE, R^2, largest error); the load-transfer analysis; the inputs' checksums.

Markdown and HTML are rendered from one list of blocks (:class:`Heading`, :class:`Paragraph`,
:class:`Table`, :class:`Bullets`, :class:`Image`), so the two never disagree. HTML is one
self-contained page (inline CSS, every text escaped); plots are linked relatively
(``plots/<name>.png``) or embedded as data URIs.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from model.run import Run
from optim.analysis import TREND_QUANTITIES, LoadTransferAnalysis, analyze_runs
from optim.result import FitReport, LoadCaseFit, ModelComparison

__all__ = [
    "Bullets",
    "Heading",
    "Image",
    "Paragraph",
    "Table",
    "analysis_blocks",
    "blocks_to_html",
    "blocks_to_markdown",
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

PER_RUN_CSV_COLUMNS = (
    "payload_kg", "run", "speed_kmh", "model", "rms_model_N", "rms_reference_N", "rms_error_pct",
    "rmse_N", "nrmse_pct", "r2", "max_abs_error_N", "n_samples", "weight", "cv_nrmse_pct",
    "cv_rms_error_pct",
)
"""Leading columns of ``runs.csv``; each compared model adds ``<model>_nrmse_pct`` and
``<model>_rms_error_pct``. ``cv_*`` score the run when it was held out of its load case's fit."""


# -- document model -------------------------------------------------------------------------

@dataclass(frozen=True)
class Heading:
    level: int
    text: str


@dataclass(frozen=True)
class Paragraph:
    text: str


@dataclass(frozen=True)
class Table:
    """``align`` has one character per column: ``l`` left, ``r`` right."""

    headers: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    align: str = ""


@dataclass(frozen=True)
class Bullets:
    items: tuple[str, ...]
    kind: str = ""  # "warning" renders highlighted in HTML


@dataclass(frozen=True)
class Image:
    name: str
    src: str
    alt: str = ""


Block = Heading | Paragraph | Table | Bullets | Image


def _md_text(text: str) -> str:
    # "<" would let a run name open raw HTML inside Markdown.
    return str(text).replace("<", "&lt;").replace("\n", " ")


def _md_cell(text: str) -> str:
    return _md_text(text).replace("|", "\\|")


def blocks_to_markdown(blocks: Sequence[Block]) -> str:
    """Markdown (CommonMark with GitHub tables) of ``blocks``."""
    out: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            out += ["#" * b.level + " " + _md_text(b.text), ""]
        elif isinstance(b, Paragraph):
            out += [_md_text(b.text), ""]
        elif isinstance(b, Table):
            align = b.align or "l" * len(b.headers)
            out.append("| " + " | ".join(_md_cell(h) for h in b.headers) + " |")
            out.append("|" + "|".join("---:" if a == "r" else "---" for a in align) + "|")
            out += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in b.rows]
            out.append("")
        elif isinstance(b, Bullets):
            out += [f"- {_md_text(i)}" for i in b.items] + [""]
        elif isinstance(b, Image):
            alt = _md_text(b.alt or b.name).replace("[", "(").replace("]", ")")
            out += [f"![{alt}]({b.src.replace(' ', '%20')})", ""]
    return "\n".join(out).rstrip("\n") + "\n"


_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 2em auto;
       max-width: 1100px; padding: 0 1em; color: #1b1b1b; line-height: 1.45; }
h1, h2, h3 { line-height: 1.2; }
h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 2em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .92em; }
th, td { border: 1px solid #ccc; padding: .25em .6em; }
th { background: #f2f2f2; }
td.r, th.r { text-align: right; font-variant-numeric: tabular-nums; }
ul.warning { background: #fff4e5; border-left: 4px solid #e69500; padding: .5em 1em .5em 2em; }
figure { margin: 1em 0; }
figure img { max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { font-size: .85em; color: #555; }
""".strip()


def blocks_to_html(blocks: Sequence[Block], *, title: str = "hitchfit report") -> str:
    """One self-contained HTML page of ``blocks`` (inline CSS, every text escaped)."""
    e = html.escape
    body: list[str] = []
    for b in blocks:
        if isinstance(b, Heading):
            level = min(max(b.level, 1), 6)
            body.append(f"<h{level}>{e(b.text)}</h{level}>")
        elif isinstance(b, Paragraph):
            body.append(f"<p>{e(b.text)}</p>")
        elif isinstance(b, Table):
            align = b.align or "l" * len(b.headers)
            head = "".join(f'<th class="{a}">{e(h)}</th>' for h, a in zip(b.headers, align, strict=True))
            rows = "".join(
                "<tr>" + "".join(f'<td class="{a}">{e(c)}</td>' for c, a in zip(row, align, strict=True))
                + "</tr>" for row in b.rows)
            body.append(f"<table><thead><tr>{head}</tr></thead><tbody>{rows}</tbody></table>")
        elif isinstance(b, Bullets):
            cls = f' class="{e(b.kind)}"' if b.kind else ""
            body.append(f"<ul{cls}>" + "".join(f"<li>{e(i)}</li>" for i in b.items) + "</ul>")
        elif isinstance(b, Image):
            body.append(f'<figure><img src="{e(b.src)}" alt="{e(b.alt or b.name)}" loading="lazy">'
                        f"<figcaption>{e(b.name)}</figcaption></figure>")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n"
            f"<title>{e(title)}</title>\n<style>\n{_CSS}\n</style>\n</head>\n<body>\n"
            + "\n".join(body) + "\n</body>\n</html>\n")


# -- number formatting ----------------------------------------------------------------------

def _finite(x: Any) -> bool:
    return x is not None and isinstance(x, int | float) and math.isfinite(x)


def _sci(x: Any, digits: int = 4) -> str:
    """Thesis-style ``3.232e4``."""
    if not _finite(x):
        return "n/a"
    if x == 0:
        return "0"
    mantissa, exponent = f"{x:.{digits - 1}e}".split("e")
    exponent = int(exponent)
    return mantissa if exponent == 0 else f"{mantissa}e{exponent}"


def _fix(x: Any, digits: int = 2) -> str:
    return f"{x:.{digits}f}" if _finite(x) else "n/a"


def _g(x: Any, digits: int = 4) -> str:
    return f"{x:.{digits}g}" if _finite(x) else "n/a"


def _pct(x: Any) -> str:
    if not _finite(x):
        return "n/a"
    return f"{x:.4f}" if abs(x) < 0.01 else f"{x:.3g}" if abs(x) < 10 else f"{x:.1f}"


def _payload(p: float | None) -> str:
    return "all runs" if p is None else f"{p / 1e3:g} t"


def _speed(s: float | None) -> str:
    return "?" if s is None else f"{s:g} km/h"


# -- tables ---------------------------------------------------------------------------------

TABLE3_HEADERS = ("case", "RMS model (N)", "RMS reference (N)", "thesis % error", "RMSE (N)",
                  "NRMSE (%)", "R^2", "max |error| (N)")


def table3_rows(report: FitReport) -> list[tuple[str, ...]]:
    """Rows of the Table-3-style table, one per run, load cases in order."""
    rows = []
    for lc in report.load_cases:
        for m in lc.per_run:
            rows.append((
                f"{_payload(lc.payload_kg)}, {_speed(m.speed_kmh)} ({m.name})",
                _sci(m.rms_model_N), _sci(m.rms_reference_N), _pct(m.rms_error_pct),
                _sci(m.rmse_N), _fix(m.nrmse_pct), _fix(m.r2, 4), _sci(m.max_abs_error_N),
            ))
    return rows


def _mean(values) -> float | None:
    vals = [v for v in values if _finite(v)]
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
            f"{_pct(_mean(m.rms_error_pct for m in metrics))}, "
            f"NRMSE {_fix(_mean(m.nrmse_pct for m in metrics))} %, "
            f"R^2 {_fix(_mean(m.r2 for m in metrics), 4)}")
    for comp in report.comparison:
        for other, pct in comp.improvement_pct.items():
            out.append(f"{_payload(comp.payload_kg)}: {report.model} vs {other}: cost "
                       f"{_sci(comp.cost_rms_N.get(report.model))} N vs "
                       f"{_sci(comp.cost_rms_N.get(other))} N ({_signed_pct(pct)} lower)")
    return "\n".join(out) + "\n"


def _signed_pct(x: Any) -> str:
    return f"{x:+.2f} %" if _finite(x) else "n/a"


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
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(headers)

    def num(x):
        return repr(float(x)) if _finite(x) else ""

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
            writer.writerow(row)
    return buf.getvalue()


# -- report content -------------------------------------------------------------------------

def _parameter_descriptions(lc: LoadCaseFit) -> dict[str, str]:
    try:
        from model.hitch import get_model

        model = get_model(lc.model, **dict(lc.model_options or {}))
    except Exception:  # noqa: BLE001 - a report from another version must still render
        return {}
    return {p.name: p.description for p in model.parameters}


def _correlations(lc: LoadCaseFit) -> list[tuple[str, str, float]]:
    pairs, seen = [], set()
    for a, row in lc.correlation.items():
        for b, r in row.items():
            if a == b or (b, a) in seen or not _finite(r):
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
    rows = [("cost: RMS residual at the reported coefficients", f"{_sci(lc.cost_rms_N, 7)} N")]
    if lc.oracle_cost_rms_N is not None:
        rows.append(("least-squares optimum (oracle)", f"{_sci(lc.oracle_cost_rms_N, 7)} N"))
        rows.append(("reported cost above the oracle", _oracle_gap_text(lc)))
        if _finite(lc.pso_cost_rms_N) and _finite(lc.oracle_cost_rms_N) and lc.oracle_cost_rms_N > 0:
            gap = (lc.pso_cost_rms_N - lc.oracle_cost_rms_N) / lc.oracle_cost_rms_N * 100
            rows.append(("PSO alone (before polish) above the oracle", f"{_g(gap, 3)} %"))
    else:
        rows.append(("least-squares optimum (oracle)", "none: the model is nonlinear in its "
                     "parameters"))
    if lc.pso_cost_rms_N is not None:
        rows.append(("PSO best before polish", f"{_sci(lc.pso_cost_rms_N, 7)} N"))
    if lc.polish is not None:
        p = lc.polish
        rows.append(("polish (least squares from the PSO best)",
                     f"{'accepted' if p.accepted else 'rejected'}, {p.nfev} evaluations, "
                     f"{_sci(p.cost_before_rms_N, 7)} -> {_sci(p.cost_after_rms_N, 7)} N"))
    rows.append(("PSO", f"{pso.particles} particles, {pso.restarts} restarts, "
                 f"{pso.iterations_run} iterations in all, seed {pso.seed}"
                 + (f", {pso.mode}" if pso.mode else "")
                 + (f"; searched by their logarithm: {', '.join(pso.log_scaled)}"
                    if pso.log_scaled else "")))
    if pso.best_costs:
        rows.append(("best cost per restart",
                     ", ".join(_sci(c) for c in pso.best_costs) + " N"
                     + f" (spread {_sci(pso.spread_cost_rms_N)} N)"))
    if pso.stop_reasons:
        its = pso.iterations_per_restart or [None] * len(pso.stop_reasons)
        rows.append(("restarts stopped by", ", ".join(
            f"{s} ({i} it.)" if i is not None else s for s, i in zip(pso.stop_reasons, its, strict=False))))
    rows.append(("condition number of the scaled Jacobian", _sci(lc.condition_number, 3)))
    rows.append(("samples fitted", str(lc.n_samples)))
    rows.append(("time", f"{lc.elapsed_s:.2f} s"))
    return Table(("statistic", "value"), tuple(rows), "ll")


def _oracle_gap_text(lc: LoadCaseFit) -> str:
    """The gap to the oracle, with the bound on the rounding of the oracle's cost next to it
    (a gap inside that bound is no gap: the two costs are equal to working precision)."""
    text = f"{_g(lc.oracle_gap_pct, 3)} %"
    rounding, oracle = lc.oracle_rounding_rms_N, lc.oracle_cost_rms_N
    if not _finite(rounding):
        return text
    text += f" (the oracle's cost is exact to ± {_sci(rounding, 3)} N"
    if _finite(oracle) and oracle > 0:
        rounding_pct = rounding / oracle * 100
        text += f" = {_g(rounding_pct, 3)} %"
        if _finite(lc.oracle_gap_pct) and abs(lc.oracle_gap_pct) <= rounding_pct:
            text += "; the gap is within it, the costs are equal"
    return text + ")"


def _derived(lc: LoadCaseFit) -> Table:
    """Identifiable combinations of parameters (e.g. the lag's delay ``2 zeta / wn``)."""
    rows = []
    for name, d in lc.derived.items():
        value, se = d.get("value"), d.get("std_error")
        rel = (f"{abs(se / value) * 100:.3g} %" if _finite(se) and _finite(value) and value != 0
               else "n/a")
        rows.append((name, f"{_g(value, 6)} ± {_g(se, 3)}", rel, str(d.get("unit", "")),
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
        rel = (f"{abs(se / value) * 100:.3g} %" if _finite(se) and _finite(value) and value != 0
               else "n/a")
        bounds = lc.bounds.get(name)
        rows.append((
            name, _g(value, 6), "fixed" if fixed else _g(se, 3), "" if fixed else rel,
            lc.units.get(name, ""), _g(oracle.get(name), 6) if oracle else "",
            f"[{_g(bounds[0], 3)}, {_g(bounds[1], 3)}]" if bounds else "", desc.get(name, ""),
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
        rows.append((_payload(c.payload_kg), *[_sci(c.cost_rms_N.get(m)) for m in models],
                     *[_signed_pct(c.improvement_pct.get(m)) for m in others]))
    return Table(headers, tuple(rows), "l" + "r" * (len(headers) - 1))


def _comparison_runs_table(lc: LoadCaseFit, comp: ModelComparison) -> Table | None:
    models = [m for m in comp.nrmse_pct if comp.nrmse_pct[m]]
    if not models:
        return None
    headers = ("run", *[f"NRMSE {m} (%)" for m in models], *[f"thesis % error {m}" for m in models])
    rows = []
    for name in lc.runs:
        rows.append((name, *[_fix(comp.nrmse_pct[m].get(name)) for m in models],
                     *[_pct(comp.rms_error_pct.get(m, {}).get(name)) for m in models]))
    return Table(headers, tuple(rows), "l" + "r" * (len(headers) - 1))


def _cross_validation(lc: LoadCaseFit) -> Table:
    rows = tuple((f.held_out, _speed(f.speed_kmh), _fix(f.nrmse_pct), _sci(f.rmse_N), _fix(f.r2, 4),
                  _pct(f.rms_error_pct)) for f in lc.cross_validation)
    return Table(("held out", "speed", "NRMSE (%)", "RMSE (N)", "R^2", "thesis % error"), rows,
                 "llrrrr")


def _plot_src(plots: Mapping[str, str], name: str) -> str | None:
    return plots.get(name)


def analysis_blocks(analysis: LoadTransferAnalysis | Mapping[str, Any], *, level: int = 1,
                    plots: Mapping[str, str] | None = None) -> list[Block]:
    """The load-transfer section, from a :class:`~optim.analysis.LoadTransferAnalysis` or its
    :meth:`~optim.analysis.LoadTransferAnalysis.to_dict` (so a stored report re-renders)."""
    from optim import plots as plotting

    d = analysis.to_dict() if isinstance(analysis, LoadTransferAnalysis) else analysis
    plots = plots or {}
    v = d["vehicle"]
    blocks: list[Block] = [
        Heading(level, "Load-transfer analysis"),
        Paragraph(
            f"Semitrailer longitudinal load transfer (thesis Eq. 1) {d['equations']['load_transfer']}, "
            f"with H2 - H1 = {v['H2_m'] - v['H1_m']:.3f} m, B2 + C2 = {v['B2_m'] + v['C2_m']:.3f} m, "
            f"K2 = {v['K2']:g}, m2 = {d['tare_kg']:g} kg tare + payload, grade {d['grade_deg']:g} deg. "
            "F_zh and the trailer axle load follow from Eq. 2-3 (model) and, where the file has "
            "them, from Fz_H and Fz_A3 (measured). Implied K2: the K2 that best explains the "
            "measured F_zh. Load-transfer peaks are magnitudes (the transfer is negative in braking)."),
        Heading(level + 1, "Per run"),
    ]

    def kn(x, digits=1):
        return "n/a" if not _finite(x) else f"{x / 1e3:.{digits}f}"

    def ext(s, key):
        return None if s is None else s[key]

    rows = []
    for r in d["runs"]:
        rows.append((
            r["name"], "n/a" if r["payload_kg"] is None else f"{r['payload_kg'] / 1e3:g}",
            "n/a" if r["speed_kmh"] is None else f"{r['speed_kmh']:g}", r["accel_source"],
            kn(r["peak_abs_hitch_fx_N"]), kn(r["peak_abs_load_transfer_N"]),
            f"{kn(ext(r['hitch_fz_model_N'], 'max'))} / {kn(ext(r['hitch_fz_measured_N'], 'max'))}",
            f"{kn(ext(r['axle_load_model_N'], 'min'))} / {kn(ext(r['axle_load_measured_N'], 'min'))}",
            _fix(r["implied_K2"], 3),
        ))
    blocks.append(Table(
        ("run", "payload (t)", "speed (km/h)", "a_x2 from", "peak |F_xh| (kN)",
         "peak |dW_T2| (kN)", "F_zh max model / measured (kN)",
         "axle load min model / measured (kN)", "implied K2"),
        tuple(rows), "lrrlrrrrr"))
    blocks.append(Heading(level + 1, "Against initial speed"))
    rows = []
    for t in d["trends"]:
        rows.append((_payload(t["payload_kg"]), TREND_QUANTITIES.get(t["quantity"], t["quantity"]),
                     str(t["n"]),
                     "n/a" if t["slope_per_kmh"] is None else f"{t['slope_per_kmh'] / 1e3:.4g}",
                     kn(t["intercept"], 2), _fix(t["r2"], 4),
                     "n/a" if not _finite(t.get("change_pct")) else f"{t['change_pct']:+.3g}",
                     ("n/a" if not _finite(t.get("proportional_change_pct"))
                      else f"{t['proportional_change_pct']:+.3g}"),
                     _fix(t.get("elasticity"), 2)))
    blocks.append(Paragraph(
        "Change: of the trend line from the lowest to the highest speed tested, next to the change "
        "that proportionality to speed would give. Elasticity d ln(value) / d ln(speed): 1 means "
        "in proportion to speed, 0 independent of it."))
    blocks.append(Table(("payload", "quantity", "runs", "slope (kN per km/h)", "intercept (kN)",
                         "R^2", "change (%)", "in proportion (%)", "elasticity"),
                        tuple(rows), "llrrrrrrr"))
    blocks.append(Bullets(tuple(f"{_payload(t['payload_kg'])}: {t['verdict']}" for t in d["trends"])))
    notes = list(d.get("warnings", []))
    for r in d["runs"]:
        notes += [f"{r['name']}: {w}" for w in r.get("warnings", [])]
    if notes:
        blocks += [Heading(level + 1, "Notes"), Bullets(tuple(notes))]
    images = []
    if plotting.PEAKS_VS_SPEED in plots:
        images.append(Image(plotting.PEAKS_VS_SPEED, plots[plotting.PEAKS_VS_SPEED],
                            "peak |F_xh| and peak load transfer against initial speed"))
    for r in d["runs"]:
        name = plotting.load_transfer_plot_name(r["name"])
        if name in plots:
            images.append(Image(name, plots[name], f"load transfer of {r['name']}"))
    if images:
        blocks += [Heading(level + 1, "Plots"), *images]
    return blocks


def report_blocks(report: FitReport, *, analysis: LoadTransferAnalysis | Mapping | None = None,
                  plots: Mapping[str, str] | None = None) -> list[Block]:
    """Everything of the report as blocks (see the module docstring)."""
    from optim import plots as plotting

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
                             "columns say how much lower the primary model's cost is (for "
                             "'legacy', what the velocity term buys)."),
                   comp_table]
    if plotting.COEFFICIENTS in plots:
        blocks += [Heading(2, "Coefficients against payload"),
                   Image(plotting.COEFFICIENTS, plots[plotting.COEFFICIENTS],
                         "fitted coefficients against payload with standard errors")]

    for lc in report.load_cases:
        blocks.append(Heading(2, f"Load case {_payload(lc.payload_kg)}: {', '.join(lc.runs)}"))
        if lc.warnings:
            blocks.append(Bullets(tuple(lc.warnings), kind="warning"))
        blocks += [Heading(3, "Fit statistics"), _fit_statistics(lc),
                   Heading(3, "Coefficients"), _coefficients(lc)]
        if lc.derived:
            blocks += [Heading(3, "Derived quantities"),
                       Paragraph("Combinations of the coefficients that the runs determine even "
                                 "where the coefficients themselves are not separately "
                                 "identifiable (standard errors by the delta method)."),
                       _derived(lc)]
        pairs = _correlations(lc)
        blocks.append(Heading(3, "Correlations"))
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
            blocks += [Heading(3, "Leave-one-speed-out cross-validation"),
                       Paragraph("Each fold fits the load case without the held-out speed and "
                                 "scores the held-out run with those coefficients."),
                       _cross_validation(lc)]
        comp = comparisons.get(lc.payload_kg)
        if comp is not None:
            t = _comparison_runs_table(lc, comp)
            if t is not None:
                blocks += [Heading(3, "Models compared per run"), t]
        images = []
        for name in lc.runs:
            plot = plotting.fit_plot_name(name)
            if plot in plots:
                images.append(Image(plot, plots[plot], f"measured and fitted F_xh of {name}"))
        conv = plotting.convergence_plot_name(lc.payload_kg)
        if conv in plots:
            images.append(Image(conv, plots[conv], f"PSO convergence, {_payload(lc.payload_kg)}"))
        if images:
            blocks += [Heading(3, "Plots"), *images]

    if analysis is not None:
        blocks += analysis_blocks(analysis, level=2, plots=plots)

    if report.inputs or report.input_sha256:
        blocks.append(Heading(2, "Inputs"))
        inputs = report.inputs or [{"name": k, "sha256": v} for k, v in report.input_sha256.items()]
        blocks.append(Table(
            ("run", "file", "format", "payload", "speed", "samples", "sha256"),
            tuple((str(i.get("name", "")), str(i.get("source", "")), str(i.get("format", "")),
                   _payload(i.get("payload_kg")) if i.get("payload_kg") is not None else "n/a",
                   _speed(i.get("speed_kmh")), str(i.get("n_samples", "")), str(i.get("sha256", "")))
                  for i in inputs), "lllrrrl"))
    return blocks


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
    plots: bool = True,
    analysis: LoadTransferAnalysis | None = None,
    embed_plots: bool = False,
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
        Also write ``plots/<name>.png`` and ``.svg`` (names in :mod:`optim.plots`).
    analysis
        A load-transfer analysis of ``runs`` already made; default: made here.
    embed_plots
        Put the PNGs into ``report.html`` as data URIs (a single file to mail around) rather than
        linking ``plots/<name>.png``.

    Returns
    -------
    dict
        ``"report.json"``, ``"report.md"``, ``"report.html"``, ``"runs.csv"`` and
        ``"plots/<file>"`` -> path written.

    Notes
    -----
    ``report.json`` is :meth:`FitReport.to_dict` plus a ``"load_transfer"`` key holding the
    analysis's ``to_dict()`` (``FitReport.from_dict`` ignores it).
    """
    from optim import plots as plotting

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if analysis is None and runs:
        analysis = analyze_runs(runs)
    written: dict[str, Path] = {}
    plot_files: dict[str, tuple[Path, Path]] = {}
    if plots:
        plot_dir = out / "plots"
        if runs or report.load_cases:
            plot_files.update(plotting.write_fit_plots(report, runs, plot_dir))
        if analysis is not None:
            plot_files.update(plotting.write_analysis_plots(analysis, plot_dir))
        for png, svg in plot_files.values():
            written[f"plots/{png.name}"] = png
            written[f"plots/{svg.name}"] = svg
    relative = {name: f"plots/{png.name}" for name, (png, _svg) in plot_files.items()}

    d = report.to_dict()
    if analysis is not None:
        d["load_transfer"] = analysis.to_dict()
    path = out / "report.json"
    path.write_text(json.dumps(d, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    written["report.json"] = path

    path = out / "report.md"
    path.write_text(render_markdown(report, analysis=analysis, plots=relative), encoding="utf-8")
    written["report.md"] = path

    html_plots = ({name: _data_uri(png) for name, (png, _svg) in plot_files.items()}
                  if embed_plots else relative)
    path = out / "report.html"
    path.write_text(render_html(report, analysis=analysis, plots=html_plots), encoding="utf-8")
    written["report.html"] = path

    path = out / "runs.csv"
    path.write_text(per_run_csv(report), encoding="utf-8", newline="")
    written["runs.csv"] = path
    return written
