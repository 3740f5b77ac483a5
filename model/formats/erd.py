"""ERD: a text header ``name.erd`` and its data ``name.bin`` (the extension is replaced, not appended).

Header grammar, as the VehicleSim solvers write it::

    ERDFILEV2.00
    NCHAN, -1, -1, RECBYTES, 1, DT
    KEYWORD payload...            columns 1-8 the keyword, 9- the payload
    &1000   more payload...       a record longer than 1000 characters continues here
    ...
    END

``SHORTNAM`` and ``UNITSNAM`` hold NCHAN fields of 8 characters (left-justified); ``NAME``,
``LONGNAME``, ``GENNAME`` and ``RIGIBODY`` hold NCHAN fields of 32 characters (right-justified).
Neighbouring fields can touch (``Alpha_L1Alpha_L2``), so fields are sliced by width, never split on
blanks. ``NAME`` (the full names) is present when some name is longer than 8 characters.

The ``.bin`` has no header: RECBYTES-byte records of little-endian float32, all channels of one
time step together, ``n = size / RECBYTES`` exactly; time is implicit, ``t_i = XSTART + i DT``.
A RECBYTES of 8 per channel is read as float64 (no solver was seen writing it; it costs nothing).
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.errors import RunFormatError
from model.run import RawRun, first_duplicate
from model.units import si_factor

__all__ = ["ERD_MAGIC", "decode_records", "format_erd_header", "implicit_time", "implicit_time_step", "is_erd",
           "pair_sha256", "parse_erd", "write_erd"]

ERD_MAGIC = b"ERDFILEV"
LINE_WIDTH = 1000
"""Longest header line the solvers write; longer records continue on ``&1000`` lines."""
_CONTINUATION = "&1000   "
_PAYLOAD_WIDTH = LINE_WIDTH - 8
_CONTINUATION_RE = re.compile(r"^&\d+\s*$")
SHORT_WIDTH = 8
LONG_WIDTH = 32
_SHORT_KEYS = ("SHORTNAM", "UNITSNAM")
_LONG_KEYS = ("NAME", "LONGNAME", "GENNAME", "RIGIBODY")
_BOM = b"\xef\xbb\xbf"


def is_erd(data: bytes) -> bool:
    """Whether ``data`` starts like an ERD header (``ERDFILEV``), after a UTF-8 byte-order mark."""
    start = len(_BOM) if data.startswith(_BOM) else 0
    return data[start:start + 8].upper() == ERD_MAGIC


@dataclass
class _Record:
    keyword: str
    segments: list[str]
    line: int


def _records(lines: list[str], source: str) -> list[_Record]:
    records: list[_Record] = []
    for k, line in enumerate(lines[2:], start=3):
        if not line.strip():
            continue
        key = line[:8]
        if _CONTINUATION_RE.match(key):
            if not records:
                raise RunFormatError("continuation line before any keyword record",
                                     source=source, location=f"line {k}")
            records[-1].segments.append(line[8:])
            continue
        keyword = key.strip()
        records.append(_Record(keyword.upper(), [line[8:]], k))
        if keyword.upper() == "END":
            break
    return records


def _fields(record: _Record, n: int, width: int, source: str) -> list[str]:
    """The ``n`` fixed-width fields of ``record``, sliced by width.

    The solvers fill every header line to the full 1000 characters, and 992 is a multiple of both
    field widths, so a line whose trailing blanks an editor trimmed is padded back per line.
    """
    payload = "".join(record.segments)
    if len(payload) != n * width:
        payload = "".join(seg + " " * (-len(seg) % width) for seg in record.segments)
        payload = payload.ljust(n * width)
    if len(payload) > n * width and not payload[n * width:].strip():
        payload = payload[: n * width]
    if len(payload) != n * width:
        found = len(payload) / width
        raise RunFormatError(
            f"{record.keyword} record holds {found:g} fields of {width} characters; the header "
            f"(line 2) says {n} channels",
            source=source, location=f"line {record.line}",
        )
    return [payload[i * width:(i + 1) * width].strip() for i in range(n)]


def _header(data: bytes, source: str) -> tuple[int, int, float, list[str]]:
    text = data.decode("latin-1").removeprefix(_BOM.decode("latin-1"))  # as is_erd: an editor's mark
    lines = text.replace("\r\n", "\n").split("\n")
    if not lines[0].strip().upper().startswith("ERDFILEV"):
        raise RunFormatError("not an ERD header (line 1 should be 'ERDFILEV2.00')",
                             source=source, location="line 1")
    if len(lines) < 2:
        raise RunFormatError("ERD header ends after line 1", source=source, location="line 2")
    parts = [p.strip() for p in lines[1].split(",")]
    try:
        nchan, recbytes, dt = int(parts[0]), int(parts[3]), float(parts[5])
    except (IndexError, ValueError):
        raise RunFormatError(
            f"expected 'NCHAN, -1, -1, RECBYTES, 1, DT', found {lines[1][:80]!r}",
            source=source, location="line 2",
        ) from None
    if nchan <= 0:
        raise RunFormatError(f"NCHAN is {nchan}; expected at least one channel", source=source,
                             location="line 2")
    if not (dt > 0 and np.isfinite(dt)):
        raise RunFormatError(f"DT is {parts[5]!r}; expected a positive time step",
                             source=source, location="line 2")
    return nchan, recbytes, dt, lines


def decode_records(binary: bytes, *, offset: int, bytes_per_value: int, n_channels: int,
                   source: str) -> np.ndarray:
    """The records of a data file (ERD ``.bin``, VS ``.vsb``) as ``(n, n_channels)`` float64.

    Records of ``n_channels`` little-endian float32 (``bytes_per_value`` 4) or float64 (8) values
    start at byte ``offset``; what follows must be a whole, non-zero number of them.

    Raises
    ------
    RunFormatError
        Bytes over after the last whole record (named by its number), or no record at all.
    """
    recbytes = bytes_per_value * n_channels
    size = len(binary) - offset
    n, rest = divmod(size, recbytes)
    if rest:
        raise RunFormatError(
            f"{size} data bytes are not a whole number of {recbytes}-byte records "
            f"({n_channels} channels x {bytes_per_value} bytes): {n} records and {rest} bytes over",
            source=source, location=f"record {n}",
        )
    if n == 0:
        raise RunFormatError("the data file holds no records", source=source)
    dtype = "<f4" if bytes_per_value == 4 else "<f8"
    with np.errstate(invalid="ignore"):  # a signalling NaN is a NaN: build_run refuses it if used
        return np.frombuffer(binary, dtype=dtype, offset=offset).reshape(n, n_channels).astype(np.float64)


def pair_sha256(header: bytes, binary: bytes) -> str:
    """sha256 of a header file's bytes followed by its data file's (:attr:`RawRun.sha256`)."""
    digest = hashlib.sha256(header)
    digest.update(binary)  # not header + binary: that would copy the whole data file first
    return digest.hexdigest()


def parse_erd(header: bytes, binary: bytes, source: str, binary_name: str) -> RawRun:
    """Read an ERD pair.

    Parameters
    ----------
    header, binary
        The bytes of the ``.erd`` and of its ``.bin``.
    source, binary_name
        Their file names, for messages.

    Raises
    ------
    RunFormatError
        Malformed line 2, a fixed-width record whose field count disagrees with NCHAN, RECBYTES
        that is neither 4 nor 8 bytes per channel, a ``.bin`` whose size is not a whole number of
        records, an unknown ``XUNITS``.
    """
    nchan, recbytes, dt, lines = _header(header, source)
    if recbytes % nchan or recbytes // nchan not in (4, 8):
        raise RunFormatError(
            f"RECBYTES {recbytes} for {nchan} channels: expected {4 * nchan} (float32)",
            source=source, location="line 2",
        )
    if recbytes > len(binary):
        # refused here, before the name records are sliced into NCHAN fields: a .bin that holds a
        # record bounds NCHAN by the upload's size (NCHAN 10**12 would ask for terabytes)
        decode_records(binary, offset=0, bytes_per_value=recbytes // nchan, n_channels=nchan,
                       source=binary_name)
    records = _records(lines, source)
    by_key: dict[str, _Record] = {}
    for rec in records:
        by_key.setdefault(rec.keyword, rec)
    if "SHORTNAM" not in by_key:
        raise RunFormatError("no SHORTNAM record (the channel names)", source=source)
    fields: dict[str, list[str]] = {}
    for key in _SHORT_KEYS + _LONG_KEYS:
        if key in by_key:
            fields[key] = _fields(by_key[key], nchan, SHORT_WIDTH if key in _SHORT_KEYS else LONG_WIDTH,
                                  source)
    short = fields["SHORTNAM"]
    names = fields.get("NAME") or short
    names = [n or s for n, s in zip(names, short, strict=True)]
    for j, name in enumerate(names):
        if not name:
            raise RunFormatError(
                f"channel {j + 1} of {nchan} has a blank name: the SHORTNAM record holds fewer "
                f"names than NCHAN (line 2) says", source=source,
                location=f"line {by_key['SHORTNAM'].line}")
    twice = first_duplicate(names)
    if twice is not None:
        i, j = twice
        record = by_key["NAME" if "NAME" in fields else "SHORTNAM"]
        raise RunFormatError(
            f"duplicate channel name {names[j]!r} in the {record.keyword} record (channels {i + 1} "
            f"and {j + 1} of {nchan}): each channel needs a name of its own",
            source=source, location=f"line {record.line}",
        )
    units = tuple(u or None for u in fields.get("UNITSNAM", [""] * nchan))

    def text(key: str) -> str:
        rec = by_key.get(key)
        return "".join(rec.segments).strip() if rec else ""

    try:
        xstart = float(text("XSTART") or 0.0)
    except ValueError:
        raise RunFormatError(f"XSTART {text('XSTART')!r} is not a number",
                             source=source, location=f"line {by_key['XSTART'].line}") from None
    xunits = text("XUNITS") or "s"
    scale = si_factor(xunits, "time", source=source, channel="XUNITS")

    data = decode_records(binary, offset=0, bytes_per_value=recbytes // nchan, n_channels=nchan,
                          source=binary_name)
    time_s = implicit_time(xstart, dt, scale, data.shape[0], source=source, what="XSTART + i DT")
    aliases = None
    if "NAME" in fields:
        aliases = tuple((s,) if s and s != nm else () for s, nm in zip(short, names, strict=True))
    return RawRun(
        source=source,
        format="erd",
        names=tuple(names),
        units=units,
        data=data,
        time_s=time_s,
        title=text("TITLE"),
        sha256=pair_sha256(header, binary),
        long_names=tuple(fields["LONGNAME"]) if "LONGNAME" in fields else None,
        aliases=aliases,
    )


def _record_lines(keyword: str, payload: str) -> list[str]:
    """One keyword record as header lines, continued on ``&1000`` lines past 1000 characters."""
    chunks = [payload[i:i + _PAYLOAD_WIDTH] for i in range(0, len(payload), _PAYLOAD_WIDTH)] or [""]
    lines = [keyword.ljust(8)[:8] + chunks[0]]
    lines += [_CONTINUATION + c for c in chunks[1:]]
    return lines


def _short_names(raw: RawRun) -> list[str]:
    """8-character aliases: the name itself when it fits, else the file's alias, else a unique cut."""
    used: set[str] = set()
    out: list[str] = []
    for j, name in enumerate(raw.names):
        candidates = [name] if len(name) <= SHORT_WIDTH else []
        if raw.aliases is not None:
            candidates += [a for a in raw.aliases[j] if len(a) <= SHORT_WIDTH]
        candidates.append(name[:SHORT_WIDTH])
        pick = next((c for c in candidates if c not in used), None)
        k = 1
        while pick is None:
            tag = str(k)
            c = name[: SHORT_WIDTH - len(tag)] + tag
            pick = c if c not in used else None
            k += 1
        used.add(pick)
        out.append(pick)
    return out


def implicit_time(start: float, step: float, scale: float, n: int, *, source: str,
                  what: str) -> np.ndarray:
    """Sample times ``(start + i step) scale`` of a format that stores time implicitly (ERD, VS).

    Raises
    ------
    RunFormatError
        When a time overflows (a step of ``1e308``): no run has such a time base.
    """
    with np.errstate(over="ignore", invalid="ignore"):
        time_s = (start + np.arange(n) * step) * scale
    if not np.all(np.isfinite(time_s)):
        bad = int(np.flatnonzero(~np.isfinite(time_s))[0])
        raise RunFormatError(f"the time of record {bad}, {what} = {start!r} + {bad} x {step!r} "
                             "(in seconds), is beyond floating point range", source=source)
    return time_s


def implicit_time_step(time_s: np.ndarray, fmt: str) -> tuple[float, float]:
    """``(start, step)`` of a uniform time base, for formats that store time implicitly (ERD, VS).

    Raises ``ValueError`` when a sample is off the grid by more than 0.1 % of a step.
    """
    t = np.asarray(time_s, dtype=np.float64)
    if t.shape[0] < 2:
        raise ValueError(f"{fmt} needs at least two samples to state a time step")
    dt = (t[-1] - t[0]) / (t.shape[0] - 1)
    if not dt > 0 or np.max(np.abs(t - (t[0] + np.arange(t.shape[0]) * dt))) > 1e-3 * dt:
        raise ValueError(f"{fmt} stores time implicitly (start + i * step): time must be uniform")
    return float(t[0]), float(dt)


def _number(x: float) -> str:
    # the solvers print %f; keep that where it is exact, else enough digits to round-trip
    text = f"{x:f}"
    return text if float(text) == x else repr(float(x))


def format_erd_header(raw: RawRun, *, bytes_per_value: int = 4) -> bytes:
    """The ``.erd`` text for ``raw`` as the solvers lay it out."""
    t0, dt = implicit_time_step(raw.time_s, "ERD")
    n = len(raw.names)
    for name in raw.names:
        if len(name) > LONG_WIDTH:
            raise ValueError(f"channel name {name!r} is longer than the ERD's {LONG_WIDTH} characters")
    units = [u or "" for u in raw.units]
    for name, unit in zip(raw.names, units, strict=True):
        if len(unit) > SHORT_WIDTH:
            raise ValueError(f"unit {unit!r} of {name!r} is longer than the ERD's {SHORT_WIDTH} characters")
    short = _short_names(raw)
    lines = ["ERDFILEV2.00", f"{n}, -1, -1, {bytes_per_value * n}, 1, {_number(dt)}"]
    if raw.title:
        lines += _record_lines("TITLE", raw.title)
    lines += _record_lines("SHORTNAM", "".join(s.ljust(SHORT_WIDTH) for s in short))
    if any(len(name) > SHORT_WIDTH or name != s for name, s in zip(raw.names, short, strict=True)):
        lines += _record_lines("NAME", "".join(name.rjust(LONG_WIDTH) for name in raw.names))
    if raw.long_names is not None:
        lines += _record_lines("LONGNAME", "".join(ln[:LONG_WIDTH].rjust(LONG_WIDTH) for ln in raw.long_names))
    lines += _record_lines("UNITSNAM", "".join(u.ljust(SHORT_WIDTH) for u in units))
    lines += ["HISTORY written by hitchfit", "XLABEL  Time", "XUNITS  s", f"XSTART  {_number(t0)}", "END"]
    return ("\n".join(lines) + "\n").encode("latin-1")


def write_erd(raw: RawRun, path: str | Path) -> list[Path]:
    """Write ``raw`` as ``path`` (``.erd``) and its ``.bin`` beside it; returns both paths."""
    path = Path(path)
    header = format_erd_header(raw)
    bin_path = path.with_suffix(".bin")
    path.write_bytes(header)
    bin_path.write_bytes(np.ascontiguousarray(raw.data, dtype="<f4").tobytes())
    return [path, bin_path]
