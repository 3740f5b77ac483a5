"""The one error type a bad run file raises."""

from __future__ import annotations


class RunFormatError(ValueError):
    """A run file that cannot be read or used, with where and what was expected.

    Parameters
    ----------
    message
        What is wrong and what was expected.
    source
        The file name (never a full server path) the problem is in.
    location
        The line, record or channel, e.g. ``"line 7"``, ``"record 12"``, ``"channel 'Fx_H'"``.
    """

    def __init__(self, message: str, *, source: str | None = None, location: str | None = None):
        self.message = message
        self.source = source
        self.location = location
        parts = [p for p in (source, location) if p]
        super().__init__(": ".join([*parts, message]))
