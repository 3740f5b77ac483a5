"""``hitchfit export REPORT_JSON --format json|matlab|csv --out FILE``: a fit's model for use
elsewhere (see :mod:`optim.export`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.cli._args import positive_float
from app.cli.fit import CliError, error, write_error
from app.cli.predict import read_report

HELP = "export a fit's model (its report.json) as JSON, a MATLAB function file or CSV"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from optim.export import EXPORT_FORMATS

    parser.add_argument("report", type=Path, metavar="REPORT_JSON",
                        help="report.json of 'hitchfit fit' (or GET /fits/{id}/report)")
    parser.add_argument("--format", dest="fmt", choices=list(EXPORT_FORMATS), default="json",
                        help="json (model, equation, coefficients, units), matlab (a .m "
                             "function file hitchfit_<model>.m) or csv (one row per load case); "
                             "default json")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE",
                        help="file to write; a directory gets the format's file name "
                             "(hitchfit_<model>.m for matlab, which MATLAB needs)")
    parser.add_argument("--dt", type=positive_float, metavar="S",
                        help="sample interval (s) of a lag's filter, for reports that do not "
                             "record their runs' interval")


def run(args: argparse.Namespace) -> int:
    from optim.export import EXPORT_FORMATS, export, function_name
    from optim.predict import ReportError

    try:
        report = read_report(args.report)
        text = export(report, args.fmt, dt_s=args.dt)
        out = args.out
        if out.is_dir():
            stem = function_name(str(report.get("model", "model")))
            out = out / (stem + EXPORT_FORMATS[args.fmt][1] if args.fmt == "matlab"
                         else f"model{EXPORT_FORMATS[args.fmt][1]}")
        out.write_text(text, encoding="utf-8")
    except ReportError as exc:
        return error("export", f"{args.report}: {exc}")
    except CliError as exc:
        return error("export", str(exc))
    except OSError as exc:
        return write_error("export", exc, args.out)
    print(f"wrote {out}")
    if args.fmt == "matlab" and out.stem != function_name(str(report.get("model", ""))):
        print(f"note: MATLAB finds a function by its file name: name the file "
              f"{function_name(str(report['model']))}.m")
    return 0
