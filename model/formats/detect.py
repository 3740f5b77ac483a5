"""Which TruckSim format a file is, by its content; reading and writing a run in any of them.

The extension decides nothing here: a ``.csv`` that holds an ERD header is read as ERD, and a
tab-separated dictionary saved as ``.csv`` is refused. Only the pairing of a header with its
data file uses names: the ``.bin`` of ``name.erd`` is ``name.bin`` (the extension is replaced, not
appended), the ``.vsb`` of ``name.vs`` is ``name.vsb``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path, PurePath
from typing import Any

import numpy as np

from model.errors import RunFormatError
from model.formats.csv import parse_csv, sniff_csv, write_csv
from model.formats.erd import is_erd, parse_erd, write_erd
from model.formats.mat import is_mat, parse_mat, write_mat
from model.formats.mdf import is_mdf, mdf_version, parse_mdf, write_mdf
from model.formats.vs import is_vs, parse_vs, vsb_header, write_vs
from model.run import DEFAULT_CHANNELS, ROLE_QUANTITIES, RawRun, Run, build_run
from model.units import VEHICLESIM_DEFAULTS, si_factor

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

FORMATS = ("csv-native", "csv-converted", "erd", "vs32", "vs64", "mat", "mdf4")
"""Every format :func:`write_run` writes and :func:`read_raw` reads."""

PRIMARY_SUFFIXES = (".csv", ".erd", ".vs", ".mat", ".mf4", ".mdf")
"""Extensions :func:`expand_inputs` picks from a directory (the content still decides the format)."""

_SIBLING = {"erd": ".bin", "vs": ".vsb"}
_PRIMARY_OF = {".bin": ".erd", ".vsb": ".vs"}
_WHAT = {"erd": "an ERD header", "vs": "a VS header"}
_EXPECTED = ("expected a TruckSim/CarSim CSV, an ERD (.erd with its .bin), a VS (.vs with its .vsb) "
             "or a MAT v5 file, or an ASAM MDF (.mf4, .mdf)")
MANIFEST = "manifest.json"


def _name(name: str | PurePath) -> str:
    # uploads may carry client paths; messages name the file only
    return PurePath(str(name).replace("\\", "/")).name or str(name)


def _kind(data: bytes) -> str | None:
    """``erd``, ``vs``, ``mat``, ``vsb``, ``csv-native``, ``csv-converted``, or ``None`` (unknown)."""
    if is_erd(data):
        return "erd"
    if is_vs(data):
        return "vs"
    if is_mat(data):
        return "mat"
    if is_mdf(data):
        return mdf_version(data)
    if vsb_header(data) is not None:
        return "vsb"
    return sniff_csv(data)


def _describe_unknown(data: bytes) -> str:
    head = data[:4096]
    if b"\x00" in head or sum(b < 9 or 13 < b < 32 for b in head) > len(head) // 20:
        return ("binary data without a header: an ERD .bin or a VS .vsb is read through its .erd or "
                ".vs header, which must be given with it")
    first = head.decode("latin-1").replace("\r", "").split("\n", 1)[0]
    if "\t" in first:
        return ("tab-separated text, not a run: a VehicleSim output-variable dictionary "
                "(*_out_tab.txt) lists channels and their units but holds no time histories")
    return f"text whose first line is {first[:60]!r}"


def _unknown(name: str, data: bytes) -> RunFormatError:
    return RunFormatError(f"unknown format: {_describe_unknown(data)}; {_EXPECTED}", source=name)


def _classify(name: str, data: bytes) -> str | None:
    if not data:
        raise RunFormatError("empty file (0 bytes)", source=name)
    if data.isspace():  # not data.strip(): that copies the whole file to look at its ends
        raise RunFormatError(f"empty file ({len(data)} bytes of blanks only)", source=name)
    return _kind(data)


def _parse(kind: str, name: str, data: bytes, sibling_name: str | None, sibling: bytes | None) -> RawRun:
    if kind in ("csv-native", "csv-converted"):
        return parse_csv(data, name)
    if kind == "mat":
        return parse_mat(data, name)
    if kind in ("mdf4", "mdf3"):
        return parse_mdf(data, name)
    assert sibling is not None and sibling_name is not None
    if not sibling:
        raise RunFormatError(f"empty file (0 bytes), the data file of {name}", source=sibling_name)
    if kind == "erd":
        return parse_erd(data, sibling, name, sibling_name)
    return parse_vs(data, sibling, name, sibling_name)


def _missing_sibling(kind: str, name: str) -> RunFormatError:
    want = PurePath(name).with_suffix(_SIBLING[kind]).name
    return RunFormatError(
        f"missing sibling file {want!r}: {_WHAT[kind]} holds only the channel list; the data are "
        f"in the {_SIBLING[kind]} file of the same name, which must be given with it",
        source=name,
    )


def _find_sibling(path: Path, kind: str) -> Path | None:
    for suffix in (_SIBLING[kind], _SIBLING[kind].upper()):
        candidate = path.with_suffix(suffix)
        if candidate.is_file():
            return candidate
    return None


def read_raw(path: str | Path) -> RawRun:
    """Read one run file (and its ``.bin``/``.vsb`` sibling), detecting the format by content.

    Given the ``.bin`` or ``.vsb`` of a pair, reads the pair through its header.

    Raises
    ------
    RunFormatError
        No such file, empty file, unknown format, missing sibling, or anything the format's reader
        rejects; the message names the file and the line, record or channel.
    """
    path = Path(path)
    if path.suffix.lower() in _PRIMARY_OF:
        header = path.with_suffix(_PRIMARY_OF[path.suffix.lower()])
        if header.is_file():
            path = header
    if not path.is_file():
        what = "is a directory, not a run file" if path.is_dir() else "no such file"
        raise RunFormatError(what, source=str(path))
    data = path.read_bytes()
    kind = _classify(path.name, data)
    if kind is None:
        raise _unknown(path.name, data)
    if kind == "vsb":
        raise RunFormatError("a VS binary (.vsb) is read through its .vs header, which is missing",
                             source=path.name)
    sibling_path = sibling = None
    if kind in _SIBLING:
        sibling_path = _find_sibling(path, kind)
        if sibling_path is None:
            raise _missing_sibling(kind, path.name)
        sibling = sibling_path.read_bytes()
    return _parse(kind, path.name, data, sibling_path.name if sibling_path else None, sibling)


def _pair(files: Mapping[str, bytes]) -> tuple[str, str, str | None]:
    """``(kind, primary name, sibling name)`` of an upload, or a clear error."""
    if not files:
        raise RunFormatError("no files given")
    kinds = {name: _classify(_name(name), data) for name, data in files.items()}
    primaries = [n for n, k in kinds.items() if k not in (None, "vsb")]
    # float32 records can happen to read as a CSV header: named as a header's data file, it is data
    data_names = {PurePath(_name(n)).with_suffix(_SIBLING[kinds[n]]).name.lower()
                  for n in primaries if kinds[n] in _SIBLING}
    primaries = [n for n in primaries if kinds[n] in _SIBLING or _name(n).lower() not in data_names]
    if len(primaries) > 1:
        listed = ", ".join(_name(n) for n in primaries)
        raise RunFormatError(
            f"mismatched files: {listed} are each a run of their own; give one run at a time "
            "(one CSV, MAT or MDF file, an .erd with its .bin, or a .vs with its .vsb)",
            source=_name(primaries[0]),
        )
    if not primaries:
        if len(files) == 1:
            name, data = next(iter(files.items()))
            if kinds[name] == "vsb":
                raise RunFormatError("a VS binary (.vsb) without its .vs header", source=_name(name))
            raise _unknown(_name(name), data)
        listed = ", ".join(_name(n) for n in files)
        raise RunFormatError(f"none of {listed} is a run header; {_EXPECTED}", source=_name(next(iter(files))))
    primary = primaries[0]
    kind = kinds[primary]
    assert kind is not None
    others = [n for n in files if n != primary]
    if kind not in _SIBLING:
        if others:
            raise RunFormatError(
                f"mismatched files: a {kind} run is one file, but {', '.join(_name(n) for n in others)} "
                "came with it", source=_name(primary),
            )
        return kind, primary, None
    if not others:
        raise _missing_sibling(kind, _name(primary))
    if len(others) > 1:
        want = PurePath(_name(primary)).with_suffix(_SIBLING[kind]).name.lower()
        same = [n for n in others if _name(n).lower() == want]
        extra = [n for n in others if n not in same[:1]]
        raise RunFormatError(
            f"mismatched files: {_WHAT[kind]} takes one data file, but "
            f"{', '.join(_name(n) for n in (extra if same else others))} came with it",
            source=_name(primary),
        )
    sibling = others[0]
    if kind == "erd" and kinds[sibling] == "vsb":
        raise RunFormatError(
            f"mismatched pair: {_name(sibling)} is a VS binary (.vsb); an ERD header needs its .bin",
            source=_name(primary),
        )
    if kind == "vs" and kinds[sibling] != "vsb":
        looks = "an ERD .bin?" if kinds[sibling] is None else f"it reads as {kinds[sibling]}"
        raise RunFormatError(
            f"mismatched pair: {_name(sibling)} does not start with a .vsb header "
            f"(1, 0, 0, 0, 4 or 8, n_channels) ({looks}); a VS header needs its .vsb",
            source=_name(primary),
        )
    # TruckSim writes a header and its data under one name; BR10060.erd with BR10080.bin would
    # otherwise read as one run whenever the two have the same channel count.
    want = PurePath(_name(primary)).with_suffix(_SIBLING[kind]).name
    if _name(sibling).lower() != want.lower():
        raise RunFormatError(
            f"mismatched pair: {_name(sibling)} is not {want}; {_WHAT[kind]} and its data file "
            "carry the same name (rename them back to the names the solver wrote)",
            source=_name(primary),
        )
    return kind, primary, sibling


def detect_format(files: Mapping[str, bytes]) -> str:
    """The format of an upload (one of :data:`FORMATS`), by content.

    ``files`` maps file names to bytes: one CSV, MAT or MDF file, or an ``.erd`` with its ``.bin``, or a
    ``.vs`` with its ``.vsb`` (whose header says whether it is ``vs32`` or ``vs64``).
    """
    kind, _, sibling = _pair(files)
    if kind == "vs":
        assert sibling is not None
        head = vsb_header(files[sibling])
        assert head is not None
        return "vs32" if head[0] == 4 else "vs64"
    return kind


def read_raw_files(files: Mapping[str, bytes]) -> RawRun:
    """Read an upload: ``files`` maps names (for messages and pairing only) to bytes."""
    kind, primary, sibling = _pair(files)
    return _parse(kind, _name(primary), files[primary],
                  _name(sibling) if sibling else None, files[sibling] if sibling else None)


def read_run(
    path: str | Path,
    *,
    name: str | None = None,
    payload_kg: float | None = None,
    speed_kmh: float | None = None,
    channel_map: Mapping[str, str] | None = None,
) -> Run:
    """:func:`read_raw` then :func:`model.run.build_run`: the run in SI units, validated."""
    return build_run(read_raw(path), name=name, payload_kg=payload_kg, speed_kmh=speed_kmh,
                     channel_map=channel_map)


def read_run_files(
    files: Mapping[str, bytes],
    *,
    name: str | None = None,
    payload_kg: float | None = None,
    speed_kmh: float | None = None,
    channel_map: Mapping[str, str] | None = None,
) -> Run:
    """:func:`read_raw_files` then :func:`model.run.build_run`."""
    return build_run(read_raw_files(files), name=name, payload_kg=payload_kg, speed_kmh=speed_kmh,
                     channel_map=channel_map)


def write_run(raw: RawRun | Run, path: str | Path, fmt: str) -> list[Path]:
    """Write ``raw`` in ``fmt`` (one of :data:`FORMATS`) to ``path``, the primary file.

    ERD writes ``path`` and its ``.bin``, VS its ``.vsb`` beside it. Returns the files written,
    primary first. CSV and MAT have no units: channels of the roles in
    :data:`~model.run.DEFAULT_CHANNELS` are converted to VehicleSim's default units (``Vx`` km/h,
    ``Ax`` g, ...) so that they read back as what they are; other channels are written as they are.
    """
    if isinstance(raw, Run):
        raw = raw.raw
    if fmt in ("csv-native", "csv-converted", "mat"):
        raw = _in_vehiclesim_units(raw)
    if fmt in ("csv-native", "csv-converted"):
        return write_csv(raw, path, fmt)
    if fmt == "erd":
        return write_erd(raw, path)
    if fmt in ("vs32", "vs64"):
        return write_vs(raw, path, bytes_per_value=4 if fmt == "vs32" else 8)
    if fmt == "mat":
        return write_mat(raw, path)
    if fmt == "mdf4":
        return write_mdf(raw, path)
    raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")


def _in_vehiclesim_units(raw: RawRun) -> RawRun:
    """``raw`` with the channels of known roles in VehicleSim's default units.

    CSV and MAT carry no units and are read with VehicleSim's defaults, so a ``Vx`` in m/s would
    come back as km/h: convert what we know the quantity of. Other channels keep their values.
    """
    data = None
    units = list(raw.units)
    for role, channel in DEFAULT_CHANNELS.items():
        col = raw.column(channel)
        if col is None or raw.units[col] is None:
            continue
        quantity = ROLE_QUANTITIES[role]
        target = VEHICLESIM_DEFAULTS[quantity]
        factor = si_factor(raw.units[col], quantity, source=raw.source, channel=raw.names[col])
        factor /= si_factor(target, quantity)
        if factor != 1.0:
            data = raw.data.astype(np.float64, copy=True) if data is None else data
            data[:, col] *= factor
        units[col] = target
    if data is None:
        return raw
    return dataclasses.replace(raw, data=data, units=tuple(units))


def _manifest_number(entry: dict[str, Any], key: str, index: int, manifest: Path) -> float:
    value = entry[key]
    try:
        number = float(value) if not isinstance(value, bool) else math.nan
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number):
        raise RunFormatError(
            f"{key} of {entry.get('file')!r} is {value!r}; expected a finite number",
            source=str(manifest), location=f"runs[{index}]",
        )
    return number


def _manifest_runs(directory: Path, cache: dict[Path, dict[str, dict[str, Any]]]) -> dict[str, dict[str, Any]]:
    if directory in cache:
        return cache[directory]
    table: dict[str, dict[str, Any]] = {}
    manifest = directory / MANIFEST
    if manifest.is_file():
        try:
            doc = json.loads(manifest.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            where = f"line {exc.lineno}" if isinstance(exc, json.JSONDecodeError) else None
            raise RunFormatError(f"manifest is not valid JSON: {exc}", source=str(manifest),
                                 location=where) from None
        runs = doc.get("runs") if isinstance(doc, dict) else None
        if not isinstance(runs, list):
            raise RunFormatError("manifest has no 'runs' list", source=str(manifest))
        for index, entry in enumerate(runs):
            if not isinstance(entry, dict):
                continue
            kwargs = {k: _manifest_number(entry, k, index, manifest)
                      for k in ("payload_kg", "speed_kmh") if entry.get(k) is not None}
            for file in [entry.get("file"), *(entry.get("files") or [])]:
                if isinstance(file, str):
                    table.setdefault(file, kwargs)
    cache[directory] = table
    return table


def expand_inputs(paths: Iterable[str | Path]) -> list[tuple[Path, dict[str, Any]]]:
    """Files or directories -> primary run files, each with build kwargs from a ``manifest.json``.

    A directory contributes its ``.csv``, ``.erd``, ``.vs`` and ``.mat`` files, sorted by name (its
    ``.bin``/``.vsb`` siblings and ``manifest.json`` are not runs). A ``.bin``/``.vsb`` named
    explicitly stands for its header. When the file's directory has a ``manifest.json`` that lists
    it, the kwargs hold its ``payload_kg`` and ``speed_kmh``.

    Raises
    ------
    RunFormatError
        A path that does not exist, a directory without run files, an unreadable manifest.
    """
    out: list[tuple[Path, dict[str, Any]]] = []
    seen: set[Path] = set()
    cache: dict[Path, dict[str, dict[str, Any]]] = {}
    for given in paths:
        p = Path(given)
        if p.is_dir():
            files = sorted(f for f in p.iterdir()
                           if f.is_file() and f.suffix.lower() in PRIMARY_SUFFIXES and not f.name.startswith("."))
            if not files:
                raise RunFormatError(f"no run files ({', '.join(PRIMARY_SUFFIXES)}) in this directory",
                                     source=str(p))
        elif p.is_file():
            header = p.with_suffix(_PRIMARY_OF.get(p.suffix.lower(), p.suffix))
            files = [header if p.suffix.lower() in _PRIMARY_OF and header.is_file() else p]
        else:
            raise RunFormatError("no such file or directory", source=str(p))
        for f in files:
            key = f.resolve()
            if key in seen:
                continue
            seen.add(key)
            out.append((f, dict(_manifest_runs(f.parent, cache).get(f.name, {}))))
    return out
