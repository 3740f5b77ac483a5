"""``hitchfit fit``: fit a hitch model to runs, write the report, print the Table-3-style table.

Also home of the input helpers ``hitchfit analyze`` shares: reading files or directories
(payload and speed from ``BRmmsss`` names or a ``manifest.json``), ``ROLE=NAME`` channel maps.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.cli._args import add_run_options, float_arg, key_value, positive_int
from app.cli._terminal import progress_bar
from app.cli._zips import is_zip_path, zip_runs
from model.errors import RunFormatError
from model.run import Run
from optim.options import (
    DEFAULT_MODEL,
    LOOP_MODES,
    FitRequestError,
    RunMeta,
    check_run_names,
)

HELP = "fit a hitch model to runs and write report.json/.md/.html, runs.csv and plots"

EXIT_BAD_INPUT = 2


class CliError(Exception):
    """Bad input the user can fix; printed as one line, exit status 2."""


# -- argument types of fit (the number types are app.cli._args's) ---------------------------

def window_arg(text: str) -> tuple[float | None, float | None]:
    """``A:B`` seconds relative to brake onset; either side may be empty (open)."""
    start, sep, stop = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected START:STOP in seconds (e.g. 0:9 or :9), got {text!r}")
    a = float_arg(start) if start.strip() else None
    b = float_arg(stop) if stop.strip() else None
    if a is not None and b is not None and b <= a:
        raise argparse.ArgumentTypeError(f"window stop must be after its start, got {text!r}")
    return a, b


PLOT_FORMATS = ("png", "svg")


def plot_formats_arg(text: str) -> tuple[str, ...]:
    """``png``, ``svg`` or both, comma-separated (``png,svg``)."""
    formats = tuple(dict.fromkeys(f.strip().lower() for f in text.split(",") if f.strip()))
    unknown = [f for f in formats if f not in PLOT_FORMATS]
    if not formats or unknown:
        raise argparse.ArgumentTypeError(
            f"expected png, svg or png,svg, got {text!r}")
    return formats


def _json_or_text(value: str) -> Any:
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def option_arg(text: str) -> tuple[str, Any]:
    key, value = key_value(text, "KEY=VALUE, e.g. fz_source=load-transfer")
    return key, _json_or_text(value)


def param_value_arg(text: str) -> tuple[str, float]:
    name, value = key_value(text, "PARAMETER=VALUE, e.g. A23=0")
    return name, float_arg(value)


def bound_arg(text: str) -> tuple[str, tuple[float, float]]:
    name, value = key_value(text, "PARAMETER=LOW:HIGH, e.g. A21=-5e3:5e3")
    low, sep, high = value.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected PARAMETER=LOW:HIGH, got {text!r}")
    lo, hi = float_arg(low), float_arg(high)
    if hi <= lo:
        raise argparse.ArgumentTypeError(f"bound HIGH must exceed LOW, got {text!r}")
    return name, (lo, hi)


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", metavar="INPUT",
                        help="run files (CSV, ERD, VS, MAT, MDF4), directories of them, or .zip "
                        "files of runs (e.g. a TruckSim Results folder)")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR",
                        help="directory to write into (created if missing)")
    add_run_options(parser)
    parser.add_argument("--no-plots", action="store_true", help="do not write plots/")


def load_runs(inputs: Sequence[str | Path], *, payload_kg: float | None = None,
              channel_map: dict[str, str] | None = None, command: str = "fit") -> list[Run]:
    """Read every run of ``inputs`` (files, directories, or zips of runs: the members a zip
    skips are warnings on stderr).

    Raises
    ------
    RunFormatError
        An unreadable or malformed file (the message names it).
    CliError
        Two runs with the same name.
    """
    from model.formats import expand_inputs, read_run

    runs: list[Run] = []
    origin: list[str] = []
    zips = [given for given in inputs if is_zip_path(given)]
    # files and directories first (expanded together, so a file named twice is read once)
    for path, kwargs in expand_inputs([g for g in inputs if g not in zips]):
        kw = dict(kwargs)
        if payload_kg is not None:
            kw["payload_kg"] = payload_kg
        try:
            run = read_run(path, channel_map=channel_map or None, **kw)
        except OSError as exc:
            raise RunFormatError(f"cannot read the file: {exc.strerror or exc}",
                                 source=str(path)) from None
        origin.append(str(path))
        runs.append(run)
    for given in zips:
        for where, run in zip_runs(given, command=command, payload_kg=payload_kg,
                                   channel_map=channel_map):
            origin.append(where)
            runs.append(run)
    try:
        check_run_names([RunMeta(r.name, source=p) for r, p in zip(runs, origin, strict=True)])
    except FitRequestError as exc:
        raise CliError(str(exc)) from None
    return runs


def progress_callback(enabled: bool):
    """A ``(callback, close)`` pair driving a tqdm bar on stderr, or doing nothing."""
    if not enabled:
        return None, lambda: None
    bar = progress_bar(total=100, unit="%",
                       bar_format="{l_bar}{bar}| {n:.0f}% [{elapsed}<{remaining}] {postfix}")

    def callback(p) -> None:
        bar.n = round(100.0 * min(max(p.fraction, 0.0), 1.0), 1)
        payload = "all" if p.payload_kg is None else f"{p.payload_kg / 1e3:g} t"
        bar.set_description_str(f"{p.stage} {p.model} {payload}", refresh=False)
        bar.set_postfix_str(f"best {p.best_cost_rms_N:.4g} N", refresh=False)
        bar.refresh()

    return callback, bar.close


def error(command: str, message: str) -> int:
    print(f"hitchfit {command}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def write_error(command: str, exc: OSError, out: Path) -> int:
    """:func:`error` for an output directory that cannot be written."""
    return error(command, f"cannot write {exc.filename or out}: {exc.strerror or exc}")


def plots_written(written: dict[str, Path]) -> int:
    """How many plots a report writer wrote (a plot in two formats counts once)."""
    return len({Path(k).stem for k in written if k.startswith("plots/")})


# -- the command -----------------------------------------------------------------------------

def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_input_arguments(parser)
    parser.add_argument("--model", default=DEFAULT_MODEL,
                        help=f"hitch model to fit (see 'hitchfit models'; default {DEFAULT_MODEL})")
    parser.add_argument("--model-option", type=option_arg, action="append", default=[],
                        metavar="KEY=VALUE",
                        help="model option (repeatable), e.g. fz_source=load-transfer")
    parser.add_argument("--compare", action="append", metavar="MODEL",
                        help="also fit MODEL on the same runs (repeatable; default legacy; "
                             "'none' for no comparison)")
    parser.add_argument("--particles", type=positive_int, metavar="N", help="swarm size")
    parser.add_argument("--iterations", type=positive_int, metavar="N",
                        help="iteration budget per restart")
    parser.add_argument("--restarts", type=positive_int, metavar="N", help="independent swarms")
    parser.add_argument("--seed", type=int, metavar="S", help="random seed (default 0)")
    parser.add_argument("--window", type=window_arg, metavar="A:B",
                        help="fit only the samples from A to B seconds after brake onset")
    parser.add_argument("--fix", type=param_value_arg, action="append", default=[],
                        metavar="PARAM=VALUE", help="hold a parameter fixed (repeatable)")
    parser.add_argument("--bound", type=bound_arg, action="append", default=[],
                        metavar="PARAM=LOW:HIGH", help="search bounds of a parameter (repeatable)")
    parser.add_argument("--weight", type=param_value_arg, action="append", default=[],
                        metavar="RUN=W", help="weight of a run's samples (repeatable)")
    parser.add_argument("--single-group", action="store_true",
                        help="fit all runs together, payload or not")
    parser.add_argument("--no-cross-validation", action="store_true",
                        help="skip leave-one-speed-out (and leave-one-payload-out) "
                        "cross-validation")
    parser.add_argument("--payload-model", choices=("per-load-case", "linear"),
                        default="per-load-case",
                        help="linear: also one model across payloads, every coefficient a line "
                        "in the semitrailer mass (predicts payloads not fitted)")
    parser.add_argument("--objective", choices=("equation-error", "output-error"),
                        default="equation-error",
                        help="output-error: after the least-squares fit, a swarm over the "
                        "coefficients on the closed-loop cost (F_xh with the model in place of "
                        "the semitrailer), seeded with the least-squares optimum and never "
                        "worse in the loop (default equation-error)")
    parser.add_argument("--output-error-speed-weight", type=float_arg, metavar="N_PER_MPS",
                        default=0.0,
                        help="weight of the tractor speed's error in the output-error cost, N "
                        "per m/s (default 0: F_xh alone)")
    parser.add_argument("--no-closed-loop", action="store_true",
                        help="do not run the fitted models in the closed loop (no closed-loop "
                        "metrics in the report)")
    parser.add_argument("--loop-mode", choices=LOOP_MODES, default="tyre-forces",
                        help="input mode of the closed loop (default tyre-forces: the tractor "
                        "driven by its recorded tyre forces)")
    parser.add_argument("--time-budget", type=float_arg, metavar="S",
                        help="wall-time budget of the whole job: load cases, restarts, compared models, cross-validation (s)")
    parser.add_argument("--plots", type=plot_formats_arg, metavar="FORMATS",
                        help="formats of the plots written to plots/: png (default), svg or "
                             "png,svg")
    parser.add_argument("--embed-plots", action="store_true",
                        help="embed the PNGs into report.html instead of linking plots/")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--dask-scheduler", metavar="ADDRESS", default=None,
                        help="fit each load case as a task on this Dask cluster, e.g. "
                        "tcp://10.0.0.5:8786 (the workers read the input files at the same "
                        "paths); the report is the same as a local fit's")


def _fit_options(args: argparse.Namespace):
    from optim.fit import FitOptions

    kw: dict[str, Any] = {"model": args.model, "model_options": dict(args.model_option)}
    if args.compare is not None:
        names = [n.strip() for item in args.compare for n in item.split(",") if n.strip()]
        kw["compare"] = () if names == ["none"] else tuple(n for n in names if n != args.model)
    for name in ("particles", "iterations", "restarts", "seed"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    if args.window is not None:
        kw["window_s"] = args.window
    kw["fixed"] = dict(args.fix)
    kw["bounds"] = dict(args.bound)
    kw["weights"] = dict(args.weight)
    kw["single_group"] = args.single_group
    kw["cross_validate"] = not args.no_cross_validation
    kw["payload_model"] = args.payload_model
    kw["objective"] = args.objective
    kw["output_error_speed_weight"] = args.output_error_speed_weight
    kw["closed_loop"] = not args.no_closed_loop
    kw["loop_mode"] = args.loop_mode
    if args.time_budget is not None:
        kw["time_budget_s"] = args.time_budget
    return FitOptions(**kw)


class ClusterError(Exception):
    """The Dask cluster cannot take the fit (unreachable, no workers, other versions)."""


def _dispatch(args: argparse.Namespace, runs: list[Run], options, callback):
    """The fit, in this process or on the Dask cluster of ``--dask-scheduler``; each load case
    records where it ran."""
    import os

    from optim.fit import fit_runs

    if not args.dask_scheduler:
        report = fit_runs(runs, options, callback=callback)
        for lc in report.load_cases:
            lc.executor = {"backend": "local", "worker": str(os.getpid())}
        return report
    try:
        from app.executors.dask import ClusterRefused, fit_on_cluster, security_from
        from model.formats import expand_inputs
    except ImportError:
        raise ClusterError("--dask-scheduler needs Dask: pip install 'hitchfit[dask]'") from None
    if any(is_zip_path(given) for given in args.inputs):
        raise CliError("a fit on a Dask cluster reads its run files where every worker sees "
                       "them; unzip the .zip into a shared directory and give that instead")
    sources = []
    for path, kwargs in expand_inputs(args.inputs):
        kw = dict(kwargs)
        if args.payload_kg is not None:
            kw["payload_kg"] = args.payload_kg
        sources.append((str(path), kw))
    env = os.environ
    try:
        security = security_from(env.get("HITCHFIT_DASK_TLS_CA"), env.get("HITCHFIT_DASK_TLS_CERT"),
                                 env.get("HITCHFIT_DASK_TLS_KEY"))
        return fit_on_cluster(runs, sources, options, args.dask_scheduler,
                              channel_map=dict(args.channel), security=security,
                              callback=callback)
    except (ClusterRefused, ValueError) as exc:
        raise ClusterError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from optim.options import check
    from optim.report import across_payload_text, closed_loop_text, table3_text, write_report
    from optim.result import FitInputError

    if args.no_plots and args.plots is not None:
        return error("fit", "--no-plots and --plots contradict each other: give one")
    formats = () if args.no_plots else args.plots or ("png",)
    if args.embed_plots and formats and "png" not in formats:
        return error("fit", "--embed-plots embeds the PNGs: add png to --plots "
                     "(e.g. --plots png,svg)")
    try:
        options = _fit_options(args)
        t_read = time.perf_counter()
        runs = load_runs(args.inputs, payload_kg=args.payload_kg, channel_map=dict(args.channel))
        read_s = time.perf_counter() - t_read
        # The channels are checked as the engine reads the runs (naming the file's channel).
        check(options, [RunMeta.of_run(r, with_roles=False) for r in runs])
        callback, close = progress_callback(sys.stderr.isatty() and not args.quiet)
        try:
            report = _dispatch(args, runs, options, callback)
        finally:
            close()
        report.set_timing("reading", read_s)
        written = write_report(report, runs, args.out,
                               plots=formats,
                               embed_plots=args.embed_plots)
    except (RunFormatError, FitInputError, CliError, ClusterError) as exc:
        return error("fit", str(exc))
    except OSError as exc:
        return write_error("fit", exc, args.out)
    sys.stdout.write(table3_text(report))
    sys.stdout.write(across_payload_text(report))
    sys.stdout.write(closed_loop_text(report))
    print(f"\nwrote report.json, report.md, report.html, runs.csv and {plots_written(written)} "
          f"plots to {args.out}")
    return 0
