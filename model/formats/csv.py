"""TruckSim / CarSim CSV: a ``Time,Name1,...`` header, then one row of numbers per time step.

Two writers exist and both are read here:

* the solver's own CSV (``csv-native``): ``%.13g`` joined by ``", "``, e.g. ``0.025, -0, 19050.99150209``;
* the converter's CSV (``csv-converted``): channel values rounded to float32 and printed
  ``%13.12g`` (right-justified in 13 characters) joined by ``", "``; time is printed from double.

The file carries no units: :func:`model.run.build_run` applies VehicleSim's defaults.

Parsing is one call of numpy's C tokenizer (:func:`numpy.loadtxt`) over the whole body. Only when
that fails is the text scanned row by row, to say which line and column is wrong.
"""

from __future__ import annotations

import hashlib
import io
import re
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from model.errors import RunFormatError
from model.run import RawRun, first_duplicate

__all__ = ["format_csv", "parse_csv", "sniff_csv", "write_csv"]

_SNIFF_BYTES = 1 << 16
_NAME = re.compile(r"^[^\s,\"']+$")
_NONBLANK = re.compile(rb"\S")
_BOM = b"\xef\xbb\xbf"


def _header_start(data: bytes) -> int:
    # a UTF-8 byte-order mark (an editor's, e.g. a spreadsheet's "CSV UTF-8") is not part of the
    # first channel's name
    return len(_BOM) if data.startswith(_BOM) else 0


def _first_lines(data: bytes, n: int) -> list[str]:
    start = _header_start(data)
    header_end = data.find(b"\n", start, 1 << 24)  # a wide header (many channels) is read whole
    limit = max(_SNIFF_BYTES, header_end + 1 + _SNIFF_BYTES)
    lines = data[start:limit].decode("latin-1").replace("\r\n", "\n").split("\n")
    if len(data) > limit:
        lines = lines[:-1]  # the last one may be cut
    return lines[:n]


def sniff_csv(data: bytes) -> str | None:
    """``"csv-native"`` or ``"csv-converted"`` when ``data`` looks like a VehicleSim CSV, else ``None``.

    A VehicleSim CSV has a comma-separated header of channel names and no tabs, and its rows are
    numbers. The converter pads its cells to 13 characters, so a data cell with more than the one
    blank after the comma, or a row starting with a blank, marks it. The time cell of the first
    rows (``0``, ``0.025``) is always padded by the converter, so this does not miss in practice;
    without padding the file is the solver's own.
    """
    lines = _first_lines(data, 21)
    if not lines or "\t" in lines[0] or "," not in lines[0]:
        return None
    header = [h.strip() for h in lines[0].split(",")]
    # a blank name (trailing comma) still makes a CSV: parse_csv then says which column is blank
    if not all(_NAME.match(h) or not h for h in header) or sum(bool(h) for h in header) < 2:
        return None
    if any(_is_number(h) for h in header):
        return None  # a header of numbers is data without a header
    rows = [ln for ln in lines[1:] if ln.strip()]
    if rows and not _is_number(rows[0].split(",")[0]):
        return None
    padded = any(ln.startswith(" ") or ",  " in ln for ln in rows)
    return "csv-converted" if padded else "csv-native"


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return "_" not in text


def parse_csv(data: bytes, source: str) -> RawRun:
    """Read a VehicleSim CSV.

    Parameters
    ----------
    data
        The file's bytes.
    source
        File name for messages.

    Raises
    ------
    RunFormatError
        Empty file, header without a ``Time`` column or with a blank name, no data rows, a row
        whose number of cells differs from the header's (with its line number), a cell that is
        not a number (with line and column).
    """
    fmt = sniff_csv(data)
    if fmt is None:
        raise RunFormatError("not a VehicleSim CSV (expected a header 'Time,Name1,...')", source=source)
    end = data.find(b"\n")
    header_line = data[_header_start(data): end if end >= 0 else len(data)].decode("latin-1").rstrip("\r")
    header = [h.strip() for h in header_line.split(",")]
    for j, h in enumerate(header):
        if not h:
            raise RunFormatError(f"blank channel name in the header, column {j + 1}",
                                 source=source, location="line 1")
    # the time column is found case-insensitively, so a second 'time' is a duplicate too
    twice = first_duplicate(["Time" if h.lower() == "time" else h for h in header])
    if twice is not None:
        i, j = twice
        raise RunFormatError(
            f"duplicate channel name {header[j]!r} in the header (columns {i + 1} and {j + 1}): "
            "each column needs a name of its own",
            source=source, location="line 1",
        )
    time_col = next((j for j, h in enumerate(header) if h.lower() == "time"), None)
    if time_col is None:
        raise RunFormatError(
            f"no 'Time' column in the header (first columns: {', '.join(header[:4])})",
            source=source, location="line 1",
        )
    if end < 0 or _NONBLANK.search(data, end) is None:
        raise RunFormatError("the CSV has a header but no data rows", source=source, location="line 2")
    ncols = len(header)
    with ThreadPoolExecutor(1) as pool:
        # hashlib releases the GIL: the digest costs nothing while numpy tokenizes
        digest = pool.submit(lambda: hashlib.sha256(data).hexdigest())
        table = _tokenize(data, end, header, source)
    names = tuple(h for j, h in enumerate(header) if j != time_col)
    keep = [j for j in range(ncols) if j != time_col]
    values = np.ascontiguousarray(table[:, keep]) if time_col != 0 else table[:, 1:]
    return RawRun(
        source=source,
        format=fmt,
        names=names,
        units=(None,) * len(names),
        data=values,
        time_s=np.ascontiguousarray(table[:, time_col]),
        sha256=digest.result(),
    )


def _tokenize(data: bytes, end: int, header: list[str], source: str) -> np.ndarray:
    ncols = len(header)
    try:
        # bytes in, skiprows=1: numpy's C tokenizer works on the raw bytes without a decoded copy
        table = np.loadtxt(io.BytesIO(data), delimiter=",", dtype=np.float64, ndmin=2,
                           skiprows=1, comments=None, encoding="latin-1")
    except ValueError as exc:
        _diagnose(data[end + 1:].decode("latin-1"), header, source, exc)
        raise  # _diagnose always raises; this keeps type checkers honest
    if table.shape[1] != ncols:
        _diagnose(data[end + 1:].decode("latin-1"), header, source, None)
    return table


def _diagnose(body: str, header: list[str], source: str, exc: Exception | None) -> None:
    """Find the first bad row of ``body`` and raise a :class:`RunFormatError` that names it."""
    ncols = len(header)
    for k, line in enumerate(body.split("\n")):
        line = line.rstrip("\r")
        if not line.strip():
            continue
        lineno = k + 2  # the header is line 1
        cells = line.split(",")
        if len(cells) != ncols:
            raise RunFormatError(
                f"row has {len(cells)} cells where the header has {ncols} columns",
                source=source, location=f"line {lineno}",
            )
        try:
            np.array(cells, dtype=np.float64)
        except ValueError:
            for j, cell in enumerate(cells):
                if not _is_number(cell):
                    raise RunFormatError(
                        f"cell {cell.strip()!r} in column {j + 1} ({header[j]!r}) is not a number",
                        source=source, location=f"line {lineno}, column {j + 1}",
                    ) from None
    raise RunFormatError(f"cannot read the CSV rows: {exc}", source=source) from exc


_NATIVE_CELL = "%.13g"
_CONVERTED_CELL = "%13.12g"


def format_csv(raw: RawRun, fmt: str = "csv-native") -> bytes:
    """The bytes of ``raw`` as the solver (``csv-native``) or the converter (``csv-converted``) writes them.

    The converter stores channel values as float32 (they come from a ``.bin``), so they are rounded
    to float32 before printing; time is printed from double, as in real converted files.
    """
    if fmt not in ("csv-native", "csv-converted"):
        raise ValueError(f"unknown CSV format {fmt!r}")
    for name in raw.names:
        if not _NAME.match(name) or name.lower() == "time":
            raise ValueError(f"channel name {name!r} cannot be a CSV column")
    cell = _NATIVE_CELL if fmt == "csv-native" else _CONVERTED_CELL
    data = np.asarray(raw.data, dtype=np.float64)
    if fmt == "csv-converted":
        data = data.astype(np.float32).astype(np.float64)
    table = np.column_stack([np.asarray(raw.time_s, dtype=np.float64), data])
    row = ", ".join([cell] * table.shape[1]) + "\n"
    out = io.StringIO()
    out.write(",".join(["Time", *raw.names]) + "\n")
    # one %-format per row: the per-cell work happens inside CPython's formatter, not in Python code
    out.writelines(row % tuple(r) for r in table.tolist())
    return out.getvalue().encode("ascii")


def write_csv(raw: RawRun, path: str | Path, fmt: str = "csv-native") -> list[Path]:
    """Write ``raw`` to ``path`` as a VehicleSim CSV; returns ``[path]``."""
    path = Path(path)
    path.write_bytes(format_csv(raw, fmt))
    return [path]
