"""``hitchfit`` command line.

Each sub-command lives in its own module of this package and exposes ``HELP`` (one line),
``add_arguments(parser)`` and ``run(args) -> int``; :func:`main` discovers them, so adding a
command means adding one module.
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import sys

from model.errors import RunFormatError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hitchfit",
        description="Fit hitch-force models of a tractor-semitrailer to TruckSim braking runs.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"{__name__}.{info.name}")
        command = info.name.replace("_", "-")
        p = sub.add_parser(command, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except RunFormatError as exc:
        print(f"hitchfit: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hitchfit: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # `hitchfit inspect ... | head`: the reader left; say nothing more, and keep Python's
        # exit-time flush of stdout from raising the same error again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
