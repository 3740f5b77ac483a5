"""``hitchfit models``: the catalogue of hitch models, their parameters, units and options."""

from __future__ import annotations

import argparse
import inspect
import json
import sys
from typing import Any

HELP = "list the hitch models with their parameters, units and options"

DEFAULT_MODEL = "velocity"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="machine-readable output")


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


def _parameter(p) -> dict[str, Any]:
    return {"name": p.name, "unit": p.unit, "description": p.description, "linear": p.linear}


def catalogue() -> list[dict[str, Any]]:
    """Every registered model as a JSON-safe dict (default options, plus what
    ``fz_source="load-transfer"`` adds)."""
    from model.hitch import FZ_SOURCES, MODELS, get_model

    out = []
    # The default first, then in the catalogue's own order.
    for name in sorted(MODELS, key=lambda n: n != DEFAULT_MODEL):
        model = get_model(name)
        entry = {
            "name": name,
            "default": name == DEFAULT_MODEL,
            "description": model.description,
            "linear": model.is_linear,
            "parameters": [_parameter(p) for p in model.parameters],
            "required_roles": list(model.required_roles()),
            "options": _options(MODELS[name]),
        }
        if "load-transfer" in FZ_SOURCES:
            lt = get_model(name, fz_source="load-transfer")
            have = set(model.param_names)
            entry["with_load_transfer"] = {
                "linear": lt.is_linear,
                "extra_parameters": [_parameter(p) for p in lt.parameters if p.name not in have],
                "required_roles": list(lt.required_roles()),
            }
        out.append(entry)
    return out


def catalogue_text(models: list[dict[str, Any]]) -> str:
    lines = []
    for m in models:
        kind = "linear in its coefficients" if m["linear"] else "nonlinear"
        lines.append(f"{m['name']}{' (default)' if m['default'] else ''}: {m['description']} "
                     f"[{kind}]")
        width_n = max(len(p["name"]) for p in m["parameters"])
        width_u = max(len(p["unit"]) for p in m["parameters"])
        for p in m["parameters"]:
            lines.append(f"  {p['name']:<{width_n}}  {p['unit']:<{width_u}}  "
                         f"{'linear   ' if p['linear'] else 'nonlinear'}  {p['description']}")
        lt = m.get("with_load_transfer")
        if lt and lt["extra_parameters"]:
            extra = ", ".join(f"{p['name']} ({p['unit']}, {'linear' if p['linear'] else 'nonlinear'})"
                              for p in lt["extra_parameters"])
            lines.append(f"  with fz_source=load-transfer: F_zh from thesis Eq. 1-2, adds {extra}")
        opts = ", ".join(f"{k}={json.dumps(v)}" for k, v in m["options"].items())
        if opts:
            lines.append(f"  options: {opts}")
        lines.append(f"  reads: {', '.join(m['required_roles'])} (target hitch_fx)")
        lines.append("")
    lines.append("Fit one with: hitchfit fit INPUT... --out DIR --model NAME "
                 "[--model-option KEY=VALUE]")
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    models = catalogue()
    if args.json:
        json.dump(models, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(catalogue_text(models))
    return 0
