"""``hitchfit generate OUT_DIR``: the reference simulator's braking runs, written as TruckSim would.

One file per configuration, named after the thesis (``BR10060.csv`` ... ``BR30100.csv``, or
``.erd`` + ``.bin``, ``.vs`` + ``.vsb``), and a ``manifest.json`` listing each file with its payload
and speed. All configurations are simulated in one vectorised integration
(:func:`model.reference.generate_dataset`). A progress bar is drawn on a terminal only.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from model.reference import (
    DEFAULT_PAYLOADS_KG,
    DEFAULT_SPEEDS_KMH,
    FORMAT_ALIASES,
    generate_dataset,
)

HELP = "simulate full-treadle stops with the reference model and write them as TruckSim files"


def _number_list(text: str) -> list[float]:
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", type=Path, help="directory to write into (created)")
    parser.add_argument("--format", choices=sorted(FORMAT_ALIASES), default="csv",
                        help="csv (TruckSim's native CSV), erd (.erd + .bin) or vs (.vs + .vsb, 32-bit); "
                             "default csv")
    parser.add_argument("--interval", type=_positive, default=0.025, metavar="S",
                        help="output interval in seconds (default 0.025, TruckSim's)")
    parser.add_argument("--payloads", type=_number_list, default=list(DEFAULT_PAYLOADS_KG),
                        metavar="KG,...", help="cargo masses in kg, whole tonnes (default 10000,20000,30000)")
    parser.add_argument("--speeds", type=_number_list, default=list(DEFAULT_SPEEDS_KMH),
                        metavar="KMH,...", help="initial speeds in km/h (default 60,80,100)")
    parser.add_argument("--grade", type=float, default=0.0, metavar="DEG",
                        help="road grade in degrees, uphill positive (default 0)")
    parser.add_argument("--noise", type=_non_negative, default=0.0, metavar="N",
                        help="sensor noise: Gaussian, N times each channel's standard deviation "
                             "(positions and Pbk_Con stay clean; default 0)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the noise (default 0)")


def run(args: argparse.Namespace) -> int:
    bar = None
    progress = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        try:
            size = os.get_terminal_size(sys.stderr.fileno())
        except (OSError, ValueError):
            size = os.terminal_size((0, 0))
        # a terminal that reports no size (a fresh pty) would hide the bar: tqdm draws nothing
        # beyond the screen's height
        sizing: dict[str, Any] = {"dynamic_ncols": True} if size.columns > 0 else {"ncols": 80}
        if size.lines <= 0:
            sizing["nrows"] = 24
        bar = tqdm(total=1.0, file=sys.stderr, leave=False, **sizing,
                   bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed}")

        def progress(stage: str, done: int, total: int) -> None:
            # simulation is nine tenths of the work, writing the files the rest
            frac = 0.9 * done / total if stage == "simulate" else 0.9 + 0.1 * done / total
            bar.set_description_str("simulating" if stage == "simulate" else "writing")
            bar.n = round(frac, 4)
            bar.refresh()

    try:
        manifest = generate_dataset(
            args.out_dir,
            fmt=args.format,
            payloads_kg=args.payloads,
            speeds_kmh=args.speeds,
            interval_s=args.interval,
            grade_deg=args.grade,
            noise=args.noise,
            seed=args.seed,
            progress=progress,
        )
    except (ValueError, OSError) as exc:
        if bar is not None:
            bar.close()
        what = exc if isinstance(exc, ValueError) else f"cannot write to {args.out_dir}: {exc.strerror or exc}"
        print(f"hitchfit generate: error: {what}", file=sys.stderr)
        return 2
    if bar is not None:
        bar.close()
    runs = manifest["runs"]
    print(f"wrote {len(runs)} runs ({manifest['generator']['format']}) and manifest.json to {args.out_dir}")
    for entry in runs:
        print(f"  {entry['name']}: {', '.join(entry['files'])}  "
              f"({entry['payload_kg']:g} kg, {entry['speed_kmh']:g} km/h)")
    return 0
