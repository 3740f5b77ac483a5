"""Checks of fit reports against the published JSON Schema, shared by every test that fits.

:func:`assert_valid_report` is called on each report a test's server serves
(``service_helpers.wait_for_fit``) and, by the autouse fixture of ``tests/conftest.py``, on each
``report.json`` a test wrote under its ``tmp_path`` (``hitchfit fit``, ``write_report``, the
server's fit directories).
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

import jsonschema
import pytest

from optim.report_schema import report_json_schema


@cache
def _validator() -> jsonschema.Draft202012Validator:
    schema = report_json_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def report_errors(doc: Any) -> list[str]:
    """Every way ``doc`` breaks the schema, as ``path: message`` lines."""
    return [f"{'/'.join(str(p) for p in e.absolute_path) or '(top)'}: {e.message}"
            for e in sorted(_validator().iter_errors(doc), key=lambda e: list(e.absolute_path))]


def assert_valid_report(doc: Any, where: str = "report") -> None:
    errors = report_errors(doc)
    if errors:
        pytest.fail(f"{where} does not validate against the report schema:\n  "
                    + "\n  ".join(errors[:20]), pytrace=False)


def assert_valid_report_files(root: Path) -> int:
    """Validate every ``report.json`` under ``root``; returns how many there were."""
    n = 0
    for path in sorted(root.rglob("report.json")):
        if ".partial-" in str(path):
            continue  # a fit directory still being written (the rename makes it final)
        assert_valid_report(json.loads(path.read_text(encoding="utf-8")), str(path))
        n += 1
    return n


def _resolve(schema: dict[str, Any], node: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        node = schema["$defs"][node["$ref"].rsplit("/", 1)[-1]]
    return node


def undeclared_keys(doc: Any) -> list[str]:
    """Paths of the keys of ``doc`` that the schema does not name (allowed, but undocumented)."""
    schema = report_json_schema()
    out: list[str] = []

    def walk(value: Any, node: dict[str, Any], path: str) -> None:
        node = _resolve(schema, node)
        if value is None:
            return
        if "anyOf" in node:
            branches = [_resolve(schema, b) for b in node["anyOf"]]
            kind = "object" if isinstance(value, dict) else "array" if isinstance(value, list) \
                else None
            for b in branches:
                if b.get("type") == kind:
                    walk(value, b, path)
            return
        if isinstance(value, dict):
            props = node.get("properties")
            if props is None:
                extra = node.get("additionalProperties")
                if isinstance(extra, dict):
                    for k, v in value.items():
                        walk(v, extra, f"{path}/{k}")
                return
            for k, v in value.items():
                if k in props:
                    walk(v, props[k], f"{path}/{k}")
                else:
                    out.append(f"{path}/{k}")
        elif isinstance(value, list) and isinstance(node.get("items"), dict):
            for i, v in enumerate(value):
                walk(v, node["items"], f"{path}/{i}")

    walk(doc, schema, "")
    return out
