"""TruckSim / CarSim run files: read any format by content, write every format.

One module per format (:mod:`~model.formats.csv`, :mod:`~model.formats.erd`,
:mod:`~model.formats.vs`, :mod:`~model.formats.mat`), and :mod:`~model.formats.detect`, which
tells them apart and is the entry point everything else uses.
"""

from model.formats.detect import (
    FORMATS,
    PRIMARY_SUFFIXES,
    detect_format,
    expand_inputs,
    read_raw,
    read_raw_files,
    read_run,
    read_run_files,
    write_run,
)

__all__ = [
    "FORMATS",
    "PRIMARY_SUFFIXES",
    "detect_format",
    "expand_inputs",
    "read_raw",
    "read_raw_files",
    "read_run",
    "read_run_files",
    "write_run",
]
