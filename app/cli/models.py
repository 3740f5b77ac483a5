"""``hitchfit models``: the catalogue of hitch models, their parameters, units and options."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from app.catalogue import catalogue

HELP = "list the hitch models with their parameters, units and options"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="machine-readable output")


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
