"""CSV that a spreadsheet opens as data, never as formulas: one writer for every CSV hitchfit writes.

A spreadsheet treats a cell that starts with ``=``, ``+``, ``-`` or ``@`` as a formula (and tab
or carriage return lead some of them to one), so a run named ``=HYPERLINK("http://...","x")``
would become a live link in ``runs.csv``. Following OWASP's advice on CSV injection, such a text
cell gets a leading ``'``, which spreadsheets show as the text itself. Numbers are written as
they are: ``-512.0`` is a number to a spreadsheet, not a formula, and the files stay numeric.
See ``docs/serving.md``.
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Iterable
from numbers import Real
from typing import IO, Any

__all__ = ["FORMULA_PREFIXES", "neutralise", "writer"]

FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")
"""First characters that make a spreadsheet read a cell as a formula."""

# A plain decimal number as hitchfit prints it (repr of a float, an integer): a spreadsheet
# reads it as a number, so it keeps its sign.
_NUMBER = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def neutralise(value: Any) -> Any:
    """``value`` made safe as one CSV cell.

    Parameters
    ----------
    value
        A cell: a number, a string, ``None``.

    Returns
    -------
    Any
        Numbers (and strings that are plain decimal numbers, such as ``"-512.0"``) and ``None``
        unchanged; any other text that starts with one of :data:`FORMULA_PREFIXES` with a
        leading ``'``.

    Examples
    --------
    >>> neutralise('=HYPERLINK("http://x","y")')
    '\\'=HYPERLINK("http://x","y")'
    >>> neutralise("-512.0"), neutralise(-512.0), neutralise("BR20080")
    ('-512.0', -512.0, 'BR20080')
    """
    if value is None or isinstance(value, bool | Real):
        return value
    text = str(value)
    if text.startswith(FORMULA_PREFIXES) and not _is_number(text):
        return "'" + text
    return text


def _is_number(text: str) -> bool:
    if not _NUMBER.match(text):
        return False
    return math.isfinite(float(text))


class _SafeWriter:
    """A :func:`csv.writer` whose rows go through :func:`neutralise` cell by cell."""

    def __init__(self, out: IO[str], **kwargs: Any):
        self._writer = csv.writer(out, **kwargs)

    def writerow(self, row: Iterable[Any]) -> Any:
        return self._writer.writerow([neutralise(cell) for cell in row])

    def writerows(self, rows: Iterable[Iterable[Any]]) -> None:
        for row in rows:
            self.writerow(row)


def writer(out: IO[str], *, lineterminator: str = "\n", **kwargs: Any) -> _SafeWriter:
    """A CSV writer on ``out`` (as :func:`csv.writer`) that neutralises formula-like text cells.

    Parameters
    ----------
    out
        A text stream.
    lineterminator, kwargs
        As for :func:`csv.writer` (default ``"\\n"`` line ends).
    """
    return _SafeWriter(out, lineterminator=lineterminator, **kwargs)
