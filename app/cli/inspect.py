"""``hitchfit inspect FILE...``: what a run file holds, in any TruckSim format.

Works on any readable run: what the channels cannot give (a CarSim run has no hitch force) is
reported as ``null`` / ``-``; only fitting needs the hitch channels.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from app.cli._args import add_run_options, float_arg
from app.cli._zips import is_zip_path, zip_runs
from model.errors import RunFormatError
from model.formats import expand_inputs, read_raw
from model.run import ROLE_QUANTITIES, Run, build_run
from model.summary import summarize

HELP = "show format, samples, channels, load case and braking figures of run files"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE",
                        help="run files (.csv, .erd, .vs, .mat, .mf4; format by content), "
                        "directories, or .zip files of runs")
    parser.add_argument("--json", action="store_true", help="print a JSON array, one object per run")
    add_run_options(parser)
    parser.add_argument("--speed-kmh", type=float_arg, default=None,
                        help="initial speed of every run (default: name, manifest, or speed channel)")


def _fmt(value: Any, unit: str = "", spec: str = ".6g") -> str:
    if value is None:
        return "-"
    return f"{value:{spec}}{(' ' + unit) if unit else ''}"


TABLE_CHANNELS = 40
"""The human table lists this many channels; ``--json`` lists all."""


def _table(rec: dict[str, Any]) -> str:
    shown = rec["channels"][:TABLE_CHANNELS]
    chans = ", ".join(f"{c['name']} [{c['units']}]" if c["units"] else c["name"] for c in shown)
    if len(rec["channels"]) > TABLE_CHANNELS:
        chans += f", ... and {len(rec['channels']) - TABLE_CHANNELS} more (--json lists all)"
    rows = [
        ("format", rec["format"]),
        ("samples", _fmt(rec["n_samples"], spec="d")),
        ("duration", _fmt(rec["duration_s"], "s")),
        ("sample interval", _fmt(rec["sample_interval_s"], "s")),
        ("payload", _fmt(rec["payload_kg"], "kg")),
        ("initial speed", _fmt(rec["speed_kmh"], "km/h")),
        ("brake onset", _fmt(rec["brake_onset_s"], "s")),
        ("peak deceleration", _fmt(rec["peak_decel_g"], "g", ".3f")),
        ("min hitch Fx", _fmt(rec["hitch_fx_min_N"], "N", ".1f")),
        ("static hitch Fz", _fmt(rec["hitch_fz_static_N"], "N", ".1f")),
        (f"channels ({len(rec['channels'])})", chans),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join([rec["name"], *(f"  {k:<{width}}  {v}" for k, v in rows)])


def _record(one: Run) -> dict[str, Any]:
    for warning in one.metadata.get("warnings", []):
        print(f"hitchfit: warning: {one.name}: {warning}", file=sys.stderr)
    return summarize(one)  # the same record the service stores


def run(args: argparse.Namespace) -> int:
    channel_map = dict(args.channel)
    unknown = sorted(set(channel_map) - set(ROLE_QUANTITIES))
    if unknown:
        print(f"hitchfit: error: unknown channel role(s) {', '.join(map(repr, unknown))}; "
              f"expected some of {', '.join(ROLE_QUANTITIES)}", file=sys.stderr)
        return 2
    records: list[dict[str, Any]] = []
    failed = 0
    zips = [given for given in args.files if is_zip_path(given)]
    try:
        # files and directories first (expanded together, so a file named twice is read once)
        runs: list[Any] = list(expand_inputs([g for g in args.files if g not in zips]))
        for given in zips:
            runs += [run for _, run in zip_runs(
                given, command="inspect", payload_kg=args.payload_kg,
                speed_kmh=args.speed_kmh, channel_map=channel_map)]
    except RunFormatError as exc:
        print(f"hitchfit: error: {exc}", file=sys.stderr)
        return 2
    for item in runs:
        if isinstance(item, Run):  # read from a zip already
            records.append(_record(item))
            continue
        path, kwargs = item
        if args.payload_kg is not None:
            kwargs["payload_kg"] = args.payload_kg
        if args.speed_kmh is not None:
            kwargs["speed_kmh"] = args.speed_kmh
        try:
            # inspection takes any readable run, even one too short to fit
            one = build_run(read_raw(path), channel_map=channel_map, min_samples=1, **kwargs)
        except RunFormatError as exc:
            print(f"hitchfit: error: {exc}", file=sys.stderr)
            failed += 1
            continue
        records.append(_record(one))
    if args.json:
        print(json.dumps(records, indent=2, allow_nan=False))
    else:
        print("\n\n".join(_table(r) for r in records))
    return 2 if failed else 0
