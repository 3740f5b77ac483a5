"""``hitchfit analyze``: load-transfer analysis of runs (no fit): analysis.json, analysis.md, plots."""

from __future__ import annotations

import argparse
import sys

from app.cli._args import float_arg
from app.cli.fit import (
    CliError,
    add_input_arguments,
    error,
    load_runs,
    plots_written,
    write_error,
)
from model.errors import RunFormatError

HELP = "load-transfer analysis of runs: peaks, F_zh and axle load, trends against speed"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    parser.add_argument("--tare-kg", type=float_arg, metavar="KG",
                        help="semitrailer tare: m2 = tare + payload (default 8730)")
    parser.add_argument("--grade-deg", type=float_arg, default=0.0, metavar="DEG",
                        help="road grade, uphill positive (default 0)")


def _kn(x: float | None) -> str:
    return "n/a" if x is None else f"{x / 1e3:.1f}"


def summary_text(analysis) -> str:
    """Peaks per run and the verdict of every trend, as fixed-width text."""
    head = ("run", "payload (t)", "speed (km/h)", "peak |F_xh| (kN)", "peak |dW_T2| (kN)",
            "F_zh max eq./meas. (kN)")
    rows = []
    for r in analysis.runs:
        s = r.summary()
        meas = s["hitch_fz_measured_N"]
        rows.append((r.name, "n/a" if r.payload_kg is None else f"{r.payload_kg / 1e3:g}",
                     "n/a" if r.speed_kmh is None else f"{r.speed_kmh:g}",
                     _kn(s["peak_abs_hitch_fx_N"]), _kn(s["peak_abs_load_transfer_N"]),
                     f"{_kn(s['hitch_fz_model_N']['max'])} / {_kn(meas['max'] if meas else None)}"))
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]

    def line(cells):
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True)))

    out = [line(head), "  ".join("-" * w for w in widths), *[line(r) for r in rows], ""]
    for t in analysis.trends:
        payload = "no payload" if t.payload_kg is None else f"{t.payload_kg / 1e3:g} t"
        out.append(f"{payload}: {t.verdict}")
    out += analysis.warnings
    return "\n".join(out) + "\n"


def run(args: argparse.Namespace) -> int:
    from optim.analysis import analyze_runs
    from optim.analysis_report import write_analysis

    kwargs = {"grade_deg": args.grade_deg}
    if args.tare_kg is not None:
        kwargs["tare_kg"] = args.tare_kg
    try:
        runs = load_runs(args.inputs, payload_kg=args.payload_kg, channel_map=dict(args.channel),
                         command="analyze")
        analysis = analyze_runs(runs, **kwargs)
        written = write_analysis(analysis, args.out, plots=not args.no_plots)
    except (RunFormatError, CliError) as exc:
        return error("analyze", str(exc))
    except OSError as exc:
        return write_error("analyze", exc, args.out)
    sys.stdout.write(summary_text(analysis))
    print(f"\nwrote analysis.json, analysis.md and {plots_written(written)} plots to {args.out}")
    return 0
