"""The hitch-model catalogue as one record per model, for ``hitchfit models --json`` and
``GET /models`` alike.

Each record: ``name``, ``default`` (the model a fit uses when none is named), ``description``,
``linear`` (linear in its coefficients), ``parameters`` (name, unit, description, linear, and
``default_bounds`` for the runs given, else ``None``), ``required_roles`` (the run roles it
reads besides the target ``hitch_fx``), ``options`` (every keyword option with its default),
``with_load_transfer`` (what ``fz_source="load-transfer"`` changes) and ``default_bounds_rule``.
``is_linear`` and ``required_channels`` repeat ``linear`` and ``required_roles`` under the names
the API has always used.
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from typing import Any

from model.errors import RunFormatError
from model.hitch import MODELS, get_model
from model.run import Run
from optim.options import DEFAULT_MODEL

__all__ = ["BOUNDS_RULE", "catalogue"]

BOUNDS_RULE = ("data-derived and sign-free: a fit searches each linear coefficient in "
               "c ± (2|c| + 10 standard errors) around its least-squares value c over the runs "
               "fitted; default_bounds here are the starting scale ±10 rms(F_xh) / rms(its "
               "regressor). Nonlinear parameters have model-specific ranges, described with each "
               "parameter. Pass ?run_ids= to see the numbers for your runs.")


def _options(cls) -> dict[str, Any]:
    """Keyword options of a model class and its bases, with their defaults."""
    out: dict[str, Any] = {}
    for klass in reversed(cls.__mro__):
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        for p in inspect.signature(init).parameters.values():
            if p.kind is p.KEYWORD_ONLY:
                default = None if p.default is p.empty else p.default
                out[p.name] = default if isinstance(default, str | int | float | bool | None) else repr(default)
    return out


def _parameter(p, bounds: dict[str, tuple[float, float]] | None = None) -> dict[str, Any]:
    return {"name": p.name, "unit": p.unit, "description": p.description, "linear": p.linear,
            "default_bounds": (bounds or {}).get(p.name)}


def _bounds(model, runs: Sequence[Run] | None) -> dict[str, tuple[float, float]] | None:
    if not runs:
        return None
    try:
        lo, hi = model.default_bounds(runs)
    except (RunFormatError, ValueError, NotImplementedError):
        return None  # the runs lack a channel this model needs
    return {p: (float(a), float(b)) for p, a, b in zip(model.param_names, lo, hi, strict=True)}


def catalogue(runs: Sequence[Run] | None = None) -> list[dict[str, Any]]:
    """Every registered model, the default first (see the module docstring); with ``runs``, each
    parameter's data-derived default bounds on them."""
    out = []
    for name in sorted(MODELS, key=lambda n: n != DEFAULT_MODEL):
        model = get_model(name)
        bounds = _bounds(model, runs)
        lt = get_model(name, fz_source="load-transfer")
        have = set(model.param_names)
        roles = list(model.required_roles())
        out.append({
            "name": name,
            "default": name == DEFAULT_MODEL,
            "description": model.description,
            "linear": model.is_linear,
            "is_linear": model.is_linear,
            "parameters": [_parameter(p, bounds) for p in model.parameters],
            "required_roles": roles,
            "required_channels": roles,
            "options": _options(MODELS[name]),
            "with_load_transfer": {
                "linear": lt.is_linear,
                "extra_parameters": [_parameter(p) for p in lt.parameters if p.name not in have],
                "required_roles": list(lt.required_roles()),
            },
            "default_bounds_rule": BOUNDS_RULE,
        })
    return out
