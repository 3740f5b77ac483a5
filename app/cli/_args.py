"""argparse value types the sub-commands share: numbers with their range, ``KEY=VALUE`` pairs,
channel roles; and the run options every command that reads runs takes.

Each raises :class:`argparse.ArgumentTypeError`, which argparse prints as
``argument --x: <message>`` and exit status 2, never a traceback. (A private module: the
sub-command discovery of :mod:`app.cli` skips names starting with ``_``.)
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from model.run import ROLE_QUANTITIES

__all__ = [
    "add_run_options",
    "channel_arg",
    "float_arg",
    "key_value",
    "non_negative_float",
    "number_list",
    "port_arg",
    "positive_float",
    "positive_int",
]


def _parse(text: str, cast: Callable[[str], float], what: str):
    try:
        return cast(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None


def float_arg(text: str) -> float:
    """A finite number."""
    value = _parse(text, float, "a number")
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    value = float_arg(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def non_negative_float(text: str) -> float:
    value = float_arg(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text!r}")
    return value


def positive_int(text: str) -> int:
    value = _parse(text, int, "a whole number")
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return value


def port_arg(text: str) -> int:
    """A TCP port, 1 to 65535."""
    value = _parse(text, int, "a TCP port number")
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port from 1 to 65535, got {text!r}")
    return value


def number_list(text: str) -> list[float]:
    """Comma-separated finite numbers, at least one."""
    try:
        values = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return values


def key_value(text: str, what: str) -> tuple[str, str]:
    """``KEY=VALUE`` with both sides non-empty (stripped); ``what`` names the expected form."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip() or not value.strip():
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return key.strip(), value.strip()


def channel_arg(text: str) -> tuple[str, str]:
    role, name = key_value(text, "ROLE=CHANNEL, e.g. hitch_fx=Fx_H2")
    if role not in ROLE_QUANTITIES:
        raise argparse.ArgumentTypeError(
            f"unknown channel role {role!r}; roles: {', '.join(ROLE_QUANTITIES)}")
    return role, name


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """``--payload-kg`` and ``--channel``: how every command that reads runs (fit, predict,
    inspect) is told what the files do not say."""
    parser.add_argument("--payload-kg", type=float_arg, metavar="N",
                        help="payload of every run, overriding names and manifest.json")
    parser.add_argument("--channel", type=channel_arg, action="append", default=[],
                        metavar="ROLE=NAME",
                        help="use channel NAME for ROLE (repeatable), e.g. hitch_fx=Fx_H2")
