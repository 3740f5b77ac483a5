"""A walk over a MAT v5 file's element tags before scipy reads it.

scipy's MAT reader trusts the byte counts in the file: a sub-element that claims to run past its
array (one changed count in an otherwise good file) crashes the process with a segmentation fault
instead of raising. This walk checks that every element lies inside its parent, that an array's
parts are the ones the format prescribes, and that numeric data hold as many values as the
dimensions say, so that only a consistent file reaches scipy.

Layout (MathWorks, "MAT-File Format", level 5): a 128-byte header ending in ``IM`` (little-endian)
or ``MI`` (big-endian); then elements, each an 8-byte tag ``(type, nbytes)`` and its data padded
to 8 bytes; a tag whose upper 16 bits are set is a small element ``(nbytes << 16 | type)`` with 4
bytes of data. A ``miMATRIX`` (14) holds array flags, dimensions, a name, then by class: numeric
data (real, and imaginary if complex), characters, cells (one ``miMATRIX`` each), struct fields.
``miCOMPRESSED`` (15) holds one zlib-compressed element.
"""

from __future__ import annotations

import math
import struct
import zlib

from model.errors import RunFormatError

__all__ = ["check_mat5"]

_MATRIX, _COMPRESSED = 14, 15
_ITEM = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8, 16: 1, 17: 2, 18: 4}
_NUMERIC_CLASSES = set(range(6, 16))  # double, single, int8 ... uint64
_CHAR, _CELL, _STRUCT, _OBJECT = 4, 1, 2, 3
_MAX_INFLATED = 1 << 30
"""Largest a compressed element may inflate to: a small upload must not become gigabytes."""


class _Bad(Exception):
    def __init__(self, offset: int, what: str):
        super().__init__(what)
        self.offset, self.what = offset, what


def _tag(buf: bytes, pos: int, end: int, e: str) -> tuple[int, int, int, int]:
    """``(type, nbytes, data start, next element)`` of the element at ``pos``."""
    if pos + 8 > end:
        raise _Bad(pos, "element tag cut short")
    first, second = struct.unpack_from(e + "II", buf, pos)
    if first >> 16:
        typ, n = first & 0xFFFF, first >> 16
        if n > 4:
            raise _Bad(pos, f"small element of {n} bytes (at most 4)")
        return typ, n, pos + 4, pos + 8
    typ, n = first, second
    start = pos + 8
    stop = start + n if typ == _COMPRESSED else start + n + (-n % 8)
    if start + n > end:
        raise _Bad(pos, f"element of {n} bytes runs past the end of its parent ({end - start} left)")
    return typ, n, start, min(stop, end)


def _data(buf: bytes, pos: int, end: int, e: str, types: set[int], what: str) -> tuple[int, int, int, int]:
    typ, n, start, nxt = _tag(buf, pos, end, e)
    if typ not in types:
        raise _Bad(pos, f"{what}: element type {typ}, expected one of {sorted(types)}")
    if typ in _ITEM and n % _ITEM[typ]:
        raise _Bad(pos, f"{what}: {n} bytes are not whole values of {_ITEM[typ]} bytes")
    return typ, n, start, nxt


def _matrix(buf: bytes, start: int, end: int, e: str, depth: int) -> None:
    if depth > 16:
        raise _Bad(start, "arrays nested more than 16 deep")
    if start == end:
        return  # an empty cell element
    _, _, p, pos = _data(buf, start, end, e, {6}, "array flags")
    flags = struct.unpack_from(e + "I", buf, p)[0] if pos - p >= 4 else 0
    cls, is_complex = flags & 0xFF, bool(flags & 0x0800)
    _, n, p, pos = _data(buf, pos, end, e, {5}, "dimensions")
    dims = struct.unpack_from(f"{e}{n // 4}i", buf, p)
    if len(dims) < 2 or min(dims) < 0:
        raise _Bad(p, f"dimensions {dims}: expected two or more sizes of at least 0")
    count = math.prod(dims)
    _, _, _, pos = _data(buf, pos, end, e, {1}, "array name")
    if cls in _NUMERIC_CLASSES:
        for part in ("real", "imaginary")[: 1 + is_complex]:
            typ, n, _, nxt = _data(buf, pos, end, e, set(_ITEM) - {16, 17, 18}, f"{part} part")
            if n != count * _ITEM[typ]:
                raise _Bad(pos, f"{part} part holds {n // _ITEM[typ]} values; the dimensions "
                                f"{'x'.join(map(str, dims))} say {count}")
            pos = nxt
    elif cls == _CHAR:
        _, _, _, pos = _data(buf, pos, end, e, set(_ITEM), "characters")
    elif cls == _CELL:
        for _ in range(count):
            pos = _child(buf, pos, end, e, depth)
    elif cls in (_STRUCT, _OBJECT):
        if cls == _OBJECT:
            _, _, _, pos = _data(buf, pos, end, e, {1}, "class name")
        _, n, p, pos = _data(buf, pos, end, e, {5}, "field name length")
        length = struct.unpack_from(e + "i", buf, p)[0] if n >= 4 else 0
        _, n, _, pos = _data(buf, pos, end, e, {1}, "field names")
        if length <= 0 or n % length:
            raise _Bad(pos, f"field names of {n} bytes are not whole names of {length}")
        for _ in range(count * (n // length)):
            pos = _child(buf, pos, end, e, depth)
    else:
        raise _Bad(start, f"array class {cls} (sparse, function handle, opaque object...) is not "
                          "read here; a channel is a numeric vector")
    if pos != end:
        raise _Bad(pos, f"{end - pos} bytes over at the end of an array")


def _child(buf: bytes, pos: int, end: int, e: str, depth: int) -> int:
    typ, n, start, nxt = _tag(buf, pos, end, e)
    if typ != _MATRIX:
        raise _Bad(pos, f"element type {typ} inside an array, expected an array (14)")
    _matrix(buf, start, start + n, e, depth + 1)
    return nxt


def _elements(buf: bytes, pos: int, e: str, inflated: bool) -> None:
    while pos < len(buf):
        if len(buf) - pos < 8 and not buf[pos:].strip(b"\x00"):
            return  # padding at the end of the file
        typ, n, start, nxt = _tag(buf, pos, len(buf), e)
        if typ == _MATRIX:
            _matrix(buf, start, start + n, e, 0)
        elif typ == _COMPRESSED and not inflated:
            inflater = zlib.decompressobj()
            try:
                inner = inflater.decompress(buf[start:start + n], _MAX_INFLATED)
            except zlib.error as exc:
                raise _Bad(pos, f"compressed element does not inflate: {exc}") from None
            if inflater.unconsumed_tail:
                raise _Bad(pos, f"compressed element inflates past {_MAX_INFLATED} bytes")
            try:
                _elements(inner, 0, e, True)
            except _Bad as bad:
                raise _Bad(pos, f"{bad.what} (byte {bad.offset} of the inflated element)") from None
        else:
            raise _Bad(pos, f"top-level element type {typ}; a MAT file holds arrays (14, 15)")
        pos = nxt


def check_mat5(data: bytes, source: str) -> None:
    """Raise :class:`RunFormatError` unless ``data`` is a structurally sound MAT v5 file.

    Parameters
    ----------
    data
        The file's bytes (starting with the 128-byte header).
    source
        File name for messages.

    Raises
    ------
    RunFormatError
        A header without the endian mark, an element that runs past its parent or the file, an
        array whose parts are not the format's, numeric data that disagree with the dimensions,
        array classes this reader does not take (sparse, function handles, opaque objects); the
        location names the byte offset.
    """
    if len(data) < 128:
        raise RunFormatError(f"MAT header cut short ({len(data)} of 128 bytes)", source=source)
    mark = data[126:128]
    if mark not in (b"IM", b"MI"):
        raise RunFormatError(f"MAT header ends in {mark!r}, expected the endian mark 'IM' or 'MI'",
                             source=source, location="byte 126")
    try:
        _elements(data, 128, "<" if mark == b"IM" else ">", False)
    except _Bad as bad:
        raise RunFormatError(f"corrupt MAT file: {bad.what}", source=source,
                             location=f"byte {bad.offset}") from None
