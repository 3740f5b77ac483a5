"""VS: a JSON header ``name.vs`` and its data ``name.vsb``.

The header is one object ``VsChannelGroup`` with ``XStart``, ``XStep``, ``XLabel``, ``XUnits``,
``Product``, ``Title``, ... and ``Channels``: one object per data column, in column order, with
``Name Aliases`` (its first element is the channel's name), ``Long Name``, ``Units``, ...

The ``.vsb`` starts with six little-endian int32 ``(1, 0, 0, 0, bytes_per_value, n_channels)``, then
records of float32 (``vs32``, TruckSim's default) or float64 (``vs64``) from byte 24. There is no
time column: ``t_i = XStart + i XStep``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model.errors import RunFormatError
from model.formats.erd import decode_records, implicit_time, implicit_time_step, pair_sha256
from model.run import RawRun, first_duplicate
from model.units import si_factor

__all__ = ["VSB_HEADER_BYTES", "format_vs_header", "is_vs", "parse_vs", "vsb_header", "write_vs"]

VSB_HEADER_BYTES = 24
_MAGIC = (1, 0, 0, 0)


def is_vs(data: bytes) -> bool:
    """Whether ``data`` looks like a ``.vs`` JSON header (an object with ``VsChannelGroup``)."""
    head = data[:4096].lstrip(b"\xef\xbb\xbf \t\r\n")
    return head.startswith(b"{") and b'"VsChannelGroup"' in head


def vsb_header(data: bytes) -> tuple[int, int] | None:
    """``(bytes_per_value, n_channels)`` when ``data`` starts with a ``.vsb`` header, else ``None``."""
    if len(data) < VSB_HEADER_BYTES:
        return None
    words = tuple(int(w) for w in np.frombuffer(data[:VSB_HEADER_BYTES], dtype="<i4"))
    if words[:4] != _MAGIC or words[4] not in (4, 8) or words[5] <= 0:
        return None
    return words[4], words[5]


def _group(header: bytes, source: str) -> dict:
    try:
        doc = json.loads(header.decode("utf-8-sig"))
    except UnicodeDecodeError as exc:
        raise RunFormatError(f"the .vs header is not UTF-8 text ({exc.reason})",
                             source=source, location=f"byte {exc.start}") from None
    except json.JSONDecodeError as exc:
        raise RunFormatError(f"the .vs header is not valid JSON: {exc.msg}",
                             source=source, location=f"line {exc.lineno}, column {exc.colno}") from None
    group = doc.get("VsChannelGroup") if isinstance(doc, dict) else None
    if not isinstance(group, dict):
        raise RunFormatError("no 'VsChannelGroup' object in the .vs header", source=source)
    channels = group.get("Channels")
    if not isinstance(channels, list) or not channels:
        raise RunFormatError("'VsChannelGroup' has no 'Channels' list", source=source)
    return group


def parse_vs(header: bytes, binary: bytes, source: str, binary_name: str) -> RawRun:
    """Read a VS pair.

    Parameters
    ----------
    header, binary
        The bytes of the ``.vs`` and of its ``.vsb``.
    source, binary_name
        Their file names, for messages.

    Raises
    ------
    RunFormatError
        Invalid JSON (with line and column), a channel without a name, a ``.vsb`` header that is
        not ``(1, 0, 0, 0, 4|8, n)`` or whose channel count disagrees with the ``.vs``, a ``.vsb``
        that is not a whole number of records, a bad ``XStart``/``XStep``/``XUnits``.
    """
    group = _group(header, source)
    names: list[str] = []
    aliases: list[tuple[str, ...]] = []
    units: list[str | None] = []
    long_names: list[str] = []
    for j, ch in enumerate(group["Channels"]):
        alias = ch.get("Name Aliases") if isinstance(ch, dict) else None
        if not isinstance(alias, list) or not alias or not isinstance(alias[0], str) or not alias[0].strip():
            raise RunFormatError("channel has no 'Name Aliases' (its first element is the name)",
                                 source=source, location=f"channel {j + 1}")
        names.append(alias[0].strip())
        aliases.append(tuple(str(a).strip() for a in alias[1:]))
        unit = ch.get("Units")
        units.append(unit.strip() or None if isinstance(unit, str) else None)
        long_names.append(str(ch.get("Long Name", "")))
    twice = first_duplicate(names)
    if twice is not None:
        i, j = twice
        raise RunFormatError(
            f"duplicate channel name {names[j]!r} (channels {i + 1} and {j + 1}): each channel "
            "needs a name of its own", source=source, location=f"channel {j + 1}",
        )
    try:
        xstart = float(group.get("XStart", 0.0))
        xstep = float(group["XStep"])
    except (KeyError, TypeError, ValueError):
        raise RunFormatError(f"'XStep' {group.get('XStep')!r} / 'XStart' {group.get('XStart')!r}: "
                             "expected numbers", source=source) from None
    if not (xstep > 0 and np.isfinite(xstep)):
        raise RunFormatError(f"'XStep' is {xstep!r}; expected a positive time step", source=source)
    if not np.isfinite(xstart):
        raise RunFormatError(f"'XStart' is {xstart!r}; expected a finite start time", source=source)
    scale = si_factor(str(group.get("XUnits") or "s"), "time", source=source, channel="XUnits")

    head = vsb_header(binary)
    if head is None:
        words = (tuple(int(w) for w in np.frombuffer(binary[:VSB_HEADER_BYTES], dtype="<i4"))
                 if len(binary) >= VSB_HEADER_BYTES else f"{len(binary)} bytes only")
        raise RunFormatError(
            f"not a VS binary: header {words}, expected six int32 (1, 0, 0, 0, 4 or 8, n_channels)",
            source=binary_name, location="header",
        )
    bpv, nchan = head
    if nchan != len(names):
        raise RunFormatError(
            f"header says {nchan} channels, its .vs header {source} lists {len(names)}",
            source=binary_name, location="header",
        )
    data = decode_records(binary, offset=VSB_HEADER_BYTES, bytes_per_value=bpv, n_channels=nchan,
                          source=binary_name)
    return RawRun(
        source=source,
        format="vs32" if bpv == 4 else "vs64",
        names=tuple(names),
        units=tuple(units),
        data=data,
        time_s=implicit_time(xstart, xstep, scale, data.shape[0], source=source,
                             what="XStart + i XStep"),
        title=str(group.get("Title") or ""),
        sha256=pair_sha256(header, binary),
        long_names=tuple(long_names),
        aliases=tuple(aliases) if any(aliases) else None,
    )


def format_vs_header(raw: RawRun) -> bytes:
    """The ``.vs`` JSON for ``raw``, with the keys and layout TruckSim writes."""
    t0, dt = implicit_time_step(raw.time_s, "VS")
    channels = []
    for j, name in enumerate(raw.names):
        alias = [name, *(raw.aliases[j] if raw.aliases is not None else ())]
        channels.append({
            "Name Aliases": alias,
            "Long Name": raw.long_names[j] if raw.long_names is not None else name,
            "Units": raw.units[j] or "",
            "Version": 2,
        })
    group = {
        "Category": "",
        "Dataset": "",
        "Product": "hitchfit",
        "Title": raw.title,
        "Version": 2,
        "XLabel": "Time",
        "XStart": t0,
        "XStep": dt,
        "XUnits": "s",
        "Channels": channels,
    }
    return json.dumps({"VsChannelGroup": group}, indent=2).encode("utf-8")


def write_vs(raw: RawRun, path: str | Path, *, bytes_per_value: int = 4) -> list[Path]:
    """Write ``raw`` as ``path`` (``.vs``) and its ``.vsb``; float32 (4) or float64 (8) values."""
    if bytes_per_value not in (4, 8):
        raise ValueError(f"bytes_per_value must be 4 or 8, not {bytes_per_value}")
    path = Path(path)
    header = format_vs_header(raw)
    head = np.array([*_MAGIC, bytes_per_value, len(raw.names)], dtype="<i4").tobytes()
    values = np.ascontiguousarray(raw.data, dtype="<f4" if bytes_per_value == 4 else "<f8")
    vsb_path = path.with_suffix(".vsb")
    path.write_bytes(header)
    vsb_path.write_bytes(head + values.tobytes())
    return [path, vsb_path]
