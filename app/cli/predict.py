"""``hitchfit predict REPORT_JSON RUN...``: a fit's model on runs, fitted or new.

Prints one line per run with the report's per-run scores (over the fit's window) and its
closed-loop F_xh NRMSE and stopping-distance error (``n/a`` without the loop's inputs); ``--json``
prints the predictions document instead (scores and series); ``--out DIR`` writes one CSV of the
series per run (``time_s, measured_N, predicted_N, residual_N``) and ``predictions.json``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from app.cli._args import add_run_options
from app.cli.fit import CliError, error, load_runs, write_error
from model.errors import RunFormatError

HELP = "predict F_xh with a fit's model on runs (its report.json) and score them"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("report", type=Path, metavar="REPORT_JSON",
                        help="report.json of 'hitchfit fit' (or GET /fits/{id}/report)")
    parser.add_argument("inputs", nargs="+", metavar="RUN",
                        help="run files (CSV, ERD, VS, MAT) or directories of them")
    parser.add_argument("--out", type=Path, metavar="DIR",
                        help="write <run>.csv series and predictions.json into DIR (created)")
    parser.add_argument("--json", action="store_true",
                        help="print the predictions (scores and series) as JSON")
    add_run_options(parser)


def read_report(path: Path) -> dict:
    """The JSON object of a report file; :class:`CliError` naming the file otherwise."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise CliError(f"cannot read the report {path}: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise CliError(f"{path} is not a text file; expected a hitchfit report.json") from None
    try:
        report = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CliError(f"{path}, line {exc.lineno}: not JSON ({exc.msg}); expected a hitchfit "
                       "report.json") from None
    if not isinstance(report, dict):
        raise CliError(f"{path} holds a JSON {type(report).__name__}, not a hitchfit report")
    return report


def _num(x) -> str:
    return "" if x is None else repr(float(x))


def _write(out: Path, document: dict, predictions) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for p in predictions:
        with open(out / f"{p.name}.csv", "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(["time_s", "measured_N", "predicted_N", "residual_N"])
            for row in p.series_rows():
                w.writerow([_num(v) for v in row])
    (out / "predictions.json").write_text(json.dumps(document, indent=1) + "\n", encoding="utf-8")


def _fmt(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def _loop(d, key: str, width: int, spec: str) -> str:
    """A closed-loop score for the table: ``unstable`` for an unstable loop, ``n/a`` without a
    loop or a value."""
    if d is not None and not d.get("stable"):
        return format("unstable", f">{width}")
    value = None if d is None else d.get(key)
    return format("n/a" if value is None else format(value, spec), f">{width}")


def run(args: argparse.Namespace) -> int:
    from optim.predict import FittedModel, ReportError, predictions_document
    from optim.result import FitInputError

    try:
        fitted = FittedModel.from_report(read_report(args.report))
        runs = load_runs(args.inputs, payload_kg=args.payload_kg, channel_map=dict(args.channel))
        predictions = fitted.predict(runs)
        document = predictions_document(fitted, predictions)
        if args.out is not None:
            _write(args.out, document, predictions)
    except ReportError as exc:
        return error("predict", f"{args.report}: {exc}")
    except (RunFormatError, FitInputError, CliError) as exc:
        return error("predict", str(exc))
    except OSError as exc:
        return write_error("predict", exc, args.out)
    if args.json:
        json.dump(document, sys.stdout)
        sys.stdout.write("\n")
        return 0
    print(f"model {fitted.model.name}; fitted payloads "
          + ", ".join("all" if p is None else f"{p:g} kg" for p in fitted.fitted_payloads_kg)
          + ("; one model across payloads (lines in the semitrailer mass)"
             if fitted.across_model is not None else "")
          + ("" if fitted.window_s is None else f"; scores over {fitted.window_s} s after brake onset"))
    print(f"{'run':<16} {'load case':>10} {'fitted':>6} {'RMS model N':>12} {'RMS meas. N':>12} "
          f"{'NRMSE %':>8} {'R2':>8} {'loop NRMSE %':>12} {'loop stop err m':>15}")
    for p in predictions:
        m = p.metrics
        case = ("lines" if p.predicted_by == "across-payload" else "all"
                if p.load_case_payload_kg is None else f"{p.load_case_payload_kg / 1e3:g} t")
        print(f"{p.name:<16} {case:>10} {'yes' if p.fitted else 'no':>6} "
              f"{_fmt(m and m.rms_model_N, '12.4g')} {_fmt(m and m.rms_reference_N, '12.4g')} "
              f"{_fmt(m and m.nrmse_pct, '8.3f')} {_fmt(m and m.r2, '8.4f')} "
              f"{_loop(p.closed_loop, 'fx_nrmse_pct', 12, '.3f')} "
              f"{_loop(p.closed_loop, 'stop_distance_error_m', 15, '+.3f')}")
        for w in p.warnings:
            print(f"  warning: {w}")
    if args.out is not None:
        print(f"\nwrote {len(predictions)} series and predictions.json to {args.out}")
    return 0
