"""One way to turn results into JSON-safe values, for reports, stored rows and command output.

JSON has no NaN or infinity, and ``json.dumps`` knows neither numpy types nor dataclasses; every
writer of hitchfit's JSON goes through :func:`json_safe` so they all agree on what a value
becomes.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Set
from pathlib import PurePath
from typing import Any

import numpy as np

__all__ = ["json_safe"]


def json_safe(value: Any) -> Any:
    """``value`` as plain JSON types, recursively.

    Parameters
    ----------
    value
        Any value: numbers, strings, ``None``, numpy scalars and arrays, mappings, sequences,
        sets, dataclass instances, paths.

    Returns
    -------
    Any
        ``None``, ``bool``, ``int``, finite ``float``, ``str``, ``list`` or ``dict`` with string
        keys: non-finite floats become ``None``, numpy scalars and arrays Python numbers and
        lists, tuples and sets lists (sets sorted when their items allow), objects with a
        ``to_dict()`` method what it returns, dataclasses dicts of their fields, paths strings, and anything else its ``str``.
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if callable(getattr(value, "to_dict", None)) and not isinstance(value, type):
        # a result object knows its own JSON form (its keys, its derived fields)
        return json_safe(value.to_dict())
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: json_safe(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, Set):
        items = [json_safe(v) for v in value]
        try:
            return sorted(items)
        except TypeError:
            return items
    if isinstance(value, PurePath):
        return str(value)
    return str(value)
