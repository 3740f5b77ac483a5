"""The report's schema: pydantic models made from the dataclasses of :mod:`optim.result`.

``report.json`` is :meth:`optim.result.FitReport.to_dict`; its structure is the dataclasses'
fields. Rather than keep a second, hand-written copy of that structure for the REST API and
the published JSON Schema, :func:`report_model` builds the pydantic models from the dataclasses
themselves: one field per dataclass field, with its type mapped to what ``to_dict`` writes
(:func:`json_type`), its default, and its description taken from the dataclass's numpydoc
``Attributes`` section. A field added to a dataclass is in the schema without further work.

What the dataclasses cannot say is stated here once:

- Every float may be ``null``: ``to_dict`` writes non-finite values (a NaN metric of a run whose
  reference is all zero, say) as ``null``.
- The dict fields whose keys the engine documents get a model (:data:`FIELD_TYPES`): the fit
  settings, the inputs, the derived quantities.
- Keys ``to_dict`` and :func:`optim.report.write_report` add beside the fields
  (:data:`EXTRA_FIELDS`): ``schema_version``, ``load_transfer``.

Every model allows additional properties: adding a field is not a breaking change and does not
bump :data:`optim.result.REPORT_SCHEMA_VERSION` (removing or renaming one does), so a reader of
version 1 must accept a version-1 document that has more fields than it knows, and the schema
says so. ``docs/report-schema.md`` gives the rules; ``docs/report.schema.json`` is
:func:`report_json_schema` as a file (``python -m optim.report_schema`` writes it).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import sys
import types
import typing
from collections.abc import Mapping, Sequence
from functools import cache
from typing import Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel, ConfigDict, Field, create_model

from optim import options as options_module
from optim.result import REPORT_SCHEMA_VERSION, FitReport

__all__ = [
    "EXTRA_FIELDS",
    "FIELD_TYPES",
    "JSON_SCHEMA_ID",
    "DerivedQuantity",
    "RunInput",
    "json_type",
    "report_json_schema",
    "report_model",
]

JSON_SCHEMA_ID = "urn:hitchfit:schema:report"
"""``$id`` of the published JSON Schema (``GET /schemas/report.json``)."""

_OPEN = ConfigDict(extra="allow")


class RunInput(BaseModel):
    """One run the fit read (``inputs[]``)."""

    model_config = _OPEN

    name: str = Field(..., description="The run's name.")
    sha256: str | None = Field(None, description="sha256 of its file(s).")
    format: str | None = Field(None, description="The file format it was read as.")
    source: str | None = Field(None, description="Where it was read from (path or upload).")
    payload_kg: float | None = Field(None, description="Cargo mass (kg).")
    speed_kmh: float | None = Field(None, description="Initial speed (km/h).")
    n_samples: int | None = Field(None, description="Samples in the run.")
    dt_s: float | None = Field(None, description="Its sample interval (s; the exported lag's "
                               "filter needs it). Reports written before it was added lack it.")


class DerivedQuantity(BaseModel):
    """A combination of parameters the runs identify (``load_cases[].derived[name]``)."""

    model_config = _OPEN

    value: float | None = Field(..., description="Its value (null when not finite).")
    std_error: float | None = Field(None, description="Delta-method standard error.")
    unit: str = Field("", description="SI unit.")
    description: str = Field("", description="What it is.")


def _settings_model() -> type[BaseModel]:
    return _model_of(options_module.FitOptions, name="FitSettings")


FIELD_TYPES: dict[tuple[str, str], Any] = {
    ("FitReport", "settings"): _settings_model,
    ("FitReport", "inputs"): list[RunInput],
    ("LoadCaseFit", "derived"): dict[str, DerivedQuantity],
}
"""(dataclass, field) -> type (or a function giving it) for the dict fields of known keys."""

EXTRA_FIELDS: dict[str, dict[str, tuple[Any, Any]]] = {
    "FitReport": {
        "schema_version": (int, Field(REPORT_SCHEMA_VERSION, ge=1, description=(
            "Version of this layout: a change that removes or renames a field bumps it; added "
            "fields do not. Reports stored before the key existed are version 1."))),
        "load_transfer": (dict[str, Any] | None, Field(None, description=(
            "The load-transfer analysis of the same runs (report.json only; "
            "optim.analysis.LoadTransferAnalysis.to_dict)."))),
    },
    # FitOptions.to_dict writes every field plus two informational keys.
    "FitSettings": {
        "pso_constants": (dict[str, float | None], Field(default_factory=dict, description=(
            "The swarm's constants (inertia w, acceleration c1 and c2)."))),
        "bh_strategy": (str, Field("", description="pyswarms' boundary handling.")),
    },
}
"""Model name -> keys written beside the dataclass's fields: name -> (type, pydantic Field)."""

_REQUIRED_EXTRAS = {"FitReport": ["schema_version"]}
# Written into every report from this version on, so required in the schema; the pydantic
# model still defaults it so that reports stored before it existed are served, as version 1.


def json_type(tp: Any) -> Any:
    """The type of what ``to_dict`` writes for a dataclass field annotated ``tp``.

    Parameters
    ----------
    tp
        A resolved annotation.

    Returns
    -------
    type
        ``float`` becomes ``float | None`` (non-finite values are written as null), tuples and
        sequences lists, mappings ``dict[str, ...]``, a dataclass its model
        (:func:`_model_of`); anything else unknown ``Any`` (accepts every value, so a new kind
        of field never fails validation).
    """
    if tp is Any or tp is None or tp is type(None):
        return tp
    if tp is float:
        return float | None
    if tp in (str, bool, int):
        return tp
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _model_of(tp)
    origin, args = get_origin(tp), get_args(tp)
    if origin is Literal:
        return tp
    if origin in (Union, types.UnionType):
        return Union[tuple(json_type(a) for a in args)]  # noqa: UP007 (built from a tuple)
    if origin in (list, tuple, set, frozenset, Sequence):
        items = {a for a in args if a is not Ellipsis}
        return list[json_type(items.pop())] if len(items) == 1 else list[Any]
    if origin in (dict, Mapping):
        return dict[str, json_type(args[1]) if args else Any]
    return Any


def _rst_to_text(text: str) -> str:
    text = re.sub(r":\w+:`~?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


def _attribute_docs(cls: type) -> dict[str, str]:
    """Name -> description from the numpydoc ``Attributes`` section of ``cls``."""
    doc = inspect.cleandoc(cls.__doc__ or "")
    section = re.search(r"^Attributes\n-+\n(.*?)(?=^\w[\w ]*\n-+\n|\Z)", doc, re.S | re.M)
    out: dict[str, str] = {}
    names: list[str] = []
    for line in section.group(1).splitlines() if section else []:
        if line and not line[0].isspace():
            names = [n.strip() for n in line.split(",") if n.strip()]
            out.update({n: "" for n in names})
        elif line.strip():
            for n in names:
                out[n] = f"{out[n]} {line.strip()}".strip()
    return {k: _rst_to_text(v) for k, v in out.items()}


def _summary(cls: type) -> str:
    doc = inspect.cleandoc(cls.__doc__ or "")
    return _rst_to_text(doc.split("\n\n", 1)[0].replace("\n", " ")) if doc else cls.__name__


@cache
def _model_of(cls: type, *, name: str | None = None) -> type[BaseModel]:
    name = name or cls.__name__
    hints = typing.get_type_hints(cls, vars(sys.modules[cls.__module__]))
    docs = _attribute_docs(cls)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        override = FIELD_TYPES.get((name, f.name))
        if override is not None and inspect.isfunction(override):
            override = override()
        tp = override if override is not None else json_type(hints[f.name])
        kw: dict[str, Any] = {"description": docs.get(f.name) or None}
        if f.default is not dataclasses.MISSING:
            kw["default"] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            kw["default_factory"] = f.default_factory
        if isinstance(kw.get("default"), tuple):
            kw["default"] = list(kw["default"])
        fields[f.name] = (tp, Field(**kw))
    fields.update(EXTRA_FIELDS.get(name, {}))
    required = _REQUIRED_EXTRAS.get(name, [])

    def extra_schema(schema: dict[str, Any]) -> None:
        if required:
            schema["required"] = sorted(set(schema.get("required", [])) | set(required))

    config = ConfigDict(extra="allow", title=name, json_schema_extra=extra_schema)
    return create_model(name, __config__=config, __doc__=_summary(cls), __module__=__name__,
                        **fields)


@cache
def report_model() -> type[BaseModel]:
    """The pydantic model of ``report.json`` (``FitReport``), its parts nested models.

    Returns
    -------
    type[pydantic.BaseModel]
        Validates a report dict (``model_validate``); its JSON Schema is the report's schema.
    """
    return _model_of(FitReport)


@cache
def _schema_text() -> str:
    schema = report_model().model_json_schema(mode="validation")
    doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": JSON_SCHEMA_ID,
           **schema}
    doc["title"] = "hitchfit report.json"
    doc["description"] = (f"report.json of a hitchfit fit, schema_version "
                          f"{REPORT_SCHEMA_VERSION} (docs/report-schema.md). {schema.get('description', '')}"
                          ).strip()
    return json.dumps(doc, indent=2, sort_keys=False) + "\n"


def report_json_schema() -> dict[str, Any]:
    """The JSON Schema (draft 2020-12) of ``report.json``: what ``docs/report.schema.json`` holds.

    Returns
    -------
    dict
        A fresh copy (callers may change it).
    """
    return json.loads(_schema_text())


def _main() -> None:
    sys.stdout.write(_schema_text())


if __name__ == "__main__":
    _main()
