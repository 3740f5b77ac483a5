"""The progress bar ``fit`` and ``generate`` draw on a terminal (tqdm on stderr)."""

from __future__ import annotations

import os
import sys
from typing import Any

__all__ = ["progress_bar"]


def progress_bar(**kwargs: Any):
    """A tqdm bar on stderr that stays visible on any terminal; ``kwargs`` go to tqdm."""
    from tqdm import tqdm

    try:
        size = os.get_terminal_size(sys.stderr.fileno())
    except (OSError, ValueError):
        size = os.terminal_size((0, 0))
    # A terminal that reports no size (a fresh pty) would get an invisible bar: tqdm hides bars
    # beyond the screen height.
    sizing: dict[str, Any] = {"dynamic_ncols": True} if size.columns > 0 else {"ncols": 80}
    if size.lines <= 0:
        sizing["nrows"] = 24
    return tqdm(file=sys.stderr, leave=False, **sizing, **kwargs)
