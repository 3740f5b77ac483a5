"""MATLAB ``.mat`` (level 5): one numeric vector variable per channel and a ``Time`` variable.

**Inferred, not confirmed.** VehicleSim can export a run as a MAT file, but no real sample was
available to this project, and its layout is not confirmed by one. What is read here is the
simplest layout that fits the project's notes ("one variable per channel short name"): a flat
file of same-length numeric vectors named by channel, ``Time`` among them. Should a real export
differ (a struct per run, units in a second variable), this reader will say so with a clear
error rather than guess. Variables that are not
numeric (strings, structs, cells) are ignored; a numeric variable that is not a vector of
``len(Time)`` values is an error that names it. MAT files carry no units, so VehicleSim's
defaults apply, as for CSV. Level 4 files without a header are not detected; MATLAB 7.3 files
(HDF5) are recognised and refused with a message saying how to re-save them.
"""

from __future__ import annotations

import hashlib
import io
import re
from pathlib import Path

import numpy as np
import scipy.io

from model.errors import RunFormatError
from model.formats.mat5_check import check_mat5
from model.run import RawRun

__all__ = ["is_mat", "parse_mat", "write_mat"]

_V5_MAGIC = b"MATLAB 5.0 MAT-file"
_V73_MAGIC = b"MATLAB 7.3 MAT-file"
_VARIABLE = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,62}$")


def is_mat(data: bytes) -> bool:
    """Whether ``data`` has a MATLAB level 5 (or 7.3) text header."""
    return data[:19] in (_V5_MAGIC, _V73_MAGIC)


def parse_mat(data: bytes, source: str) -> RawRun:
    """Read a MAT v5 run.

    Raises
    ------
    RunFormatError
        A MATLAB 7.3 (HDF5) file, a file scipy cannot read, no ``Time`` variable, no channel
        variable, or a channel variable that is not a vector as long as ``Time``.
    """
    if data[:19] == _V73_MAGIC:
        raise RunFormatError(
            "MATLAB 7.3 (HDF5) MAT files are not supported; save the run with save(..., '-v7')",
            source=source,
        )
    check_mat5(data, source)  # scipy crashes (segfault), not raises, on some inconsistent files
    try:
        variables = scipy.io.loadmat(io.BytesIO(data), squeeze_me=False, chars_as_strings=True)
    except Exception as exc:  # scipy raises several types for a corrupt file
        raise RunFormatError(f"cannot read the MAT file: {exc}", source=source) from None
    columns: dict[str, np.ndarray] = {}
    for key, value in variables.items():
        if key.startswith("__") or not isinstance(value, np.ndarray):
            continue
        if value.dtype.kind not in "biuf":
            continue  # strings, structs, cells: not channels
        if value.ndim > 2 or (value.ndim == 2 and min(value.shape) > 1):
            raise RunFormatError(
                f"variable {key!r} is a {'x'.join(map(str, value.shape))} array; a channel is a vector",
                source=source, location=f"variable {key!r}",
            )
        columns[key] = value.reshape(-1).astype(np.float64)
    time_key = next((k for k in columns if k.lower() == "time"), None)
    if time_key is None:
        raise RunFormatError(f"no 'Time' variable (found {', '.join(list(columns)[:8]) or 'none'})",
                             source=source)
    time_s = columns.pop(time_key)
    if not columns:
        raise RunFormatError("no channel variables besides 'Time'", source=source)
    for key, col in columns.items():
        if col.shape[0] != time_s.shape[0]:
            raise RunFormatError(
                f"variable {key!r} has {col.shape[0]} values where 'Time' has {time_s.shape[0]}",
                source=source, location=f"variable {key!r}",
            )
    names = tuple(columns)
    return RawRun(
        source=source,
        format="mat",
        names=names,
        units=(None,) * len(names),
        data=np.column_stack([columns[n] for n in names]),
        time_s=time_s,
        sha256=hashlib.sha256(data).hexdigest(),
    )


def write_mat(raw: RawRun, path: str | Path) -> list[Path]:
    """Write ``raw`` as a MAT v5 file: ``Time`` and one column vector per channel."""
    path = Path(path)
    for name in raw.names:
        if not _VARIABLE.match(name) or name.lower() == "time":
            raise ValueError(f"channel name {name!r} cannot be a MATLAB variable name")
    variables = {"Time": np.asarray(raw.time_s, dtype=np.float64)}
    data = np.asarray(raw.data, dtype=np.float64)
    for j, name in enumerate(raw.names):
        variables[name] = np.ascontiguousarray(data[:, j])
    with path.open("wb") as fh:
        scipy.io.savemat(fh, variables, format="5", oned_as="column")
    return [path]
