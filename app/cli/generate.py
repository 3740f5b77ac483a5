"""``hitchfit generate OUT_DIR``: the reference simulator's braking runs, written as TruckSim would.

One file per configuration, named after the thesis (``BR10060.csv`` ... ``BR30100.csv``, or
``.erd`` + ``.bin``, ``.vs`` + ``.vsb``), and a ``manifest.json`` listing each file with its payload
and speed. All configurations are simulated in one vectorised integration
(:func:`model.reference.generate_dataset`). A progress bar is drawn on a terminal only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.cli._args import float_arg, non_negative_float, number_list, positive_float
from app.cli._terminal import progress_bar
from model.reference import (
    DEFAULT_PAYLOADS_KG,
    DEFAULT_SPEEDS_KMH,
    FORMAT_ALIASES,
    generate_dataset,
)

HELP = "simulate full-treadle stops with the reference model and write them as TruckSim files"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("out_dir", metavar="OUT_DIR", type=Path, help="directory to write into (created)")
    parser.add_argument("--format", choices=sorted(FORMAT_ALIASES), default="csv",
                        help="csv (TruckSim's native CSV), erd (.erd + .bin) or vs (.vs + .vsb, 32-bit); "
                             "default csv")
    parser.add_argument("--interval", type=positive_float, default=0.025, metavar="S",
                        help="output interval in seconds (default 0.025, TruckSim's)")
    parser.add_argument("--payloads", type=number_list, default=list(DEFAULT_PAYLOADS_KG),
                        metavar="KG,...", help="cargo masses in kg, whole tonnes (default 10000,20000,30000)")
    parser.add_argument("--speeds", type=number_list, default=list(DEFAULT_SPEEDS_KMH),
                        metavar="KMH,...", help="initial speeds in km/h (default 60,80,100)")
    parser.add_argument("--grade", type=float_arg, default=0.0, metavar="DEG",
                        help="road grade in degrees, uphill positive (default 0)")
    parser.add_argument("--noise", type=non_negative_float, default=0.0, metavar="N",
                        help="sensor noise: Gaussian, N times each channel's standard deviation "
                             "(positions and Pbk_Con stay clean; default 0)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the noise (default 0)")


def run(args: argparse.Namespace) -> int:
    bar = None
    progress = None
    if sys.stderr.isatty():
        bar = progress_bar(total=1.0, bar_format="{desc} {percentage:3.0f}%|{bar}| {elapsed}")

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
