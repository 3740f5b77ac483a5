"""Zips of runs on the command line: ``inspect``, ``fit`` and ``analyze`` take a ``.zip`` (a
TruckSim ``Results`` folder, say) wherever they take a directory."""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path

from model.errors import RunFormatError
from model.formats.zipped import is_zip, read_zip
from model.run import Run

__all__ = ["is_zip_path", "zip_runs"]


def is_zip_path(path: str | Path) -> bool:
    """Whether ``path`` is a file that starts like a zip (the content decides, not the name)."""
    p = Path(path)
    if not p.is_file():
        return False
    try:
        with p.open("rb") as fh:
            return is_zip(fh.read(4))
    except OSError:
        return False


def zip_runs(path: str | Path, *, command: str, payload_kg: float | None = None,
             speed_kmh: float | None = None,
             channel_map: Mapping[str, str] | None = None) -> list[tuple[str, Run]]:
    """``(origin, run)`` for every run of the zip, ``origin`` being ``zip:member``; each skipped
    member is a warning on stderr.

    Raises
    ------
    RunFormatError
        The zip refused as a whole (unsafe member, over a limit) or unreadable: no run is used.
    """
    p = Path(path)
    try:
        contents = read_zip(p, payload_kg=payload_kg, speed_kmh=speed_kmh,
                            channel_map=channel_map or None)
    except OSError as exc:
        raise RunFormatError(f"cannot read the file: {exc.strerror or exc}", source=str(p)) from None
    for item in contents.skipped:
        print(f"hitchfit {command}: warning: {p}: skipped {item['member']}: {item['reason']}",
              file=sys.stderr)
    if not contents.runs:
        raise RunFormatError("no run in this zip (every member was skipped, see the warnings)",
                             source=str(p))
    return [(f"{p}:{next(iter(zr.files))}", zr.run) for zr in contents.runs]
