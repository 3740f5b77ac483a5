"""``GET /schemas/report.json``: the JSON Schema of ``report.json`` (public, like /openapi.json).

Batch users who only ever see ``report.json`` files (``hitchfit fit``) validate them against it;
``docs/report.schema.json`` is the same document (``docs/report-schema.md``).
"""

from __future__ import annotations

import json
from functools import cache

from fastapi import APIRouter, Response

from optim.report_schema import report_json_schema

router = APIRouter(tags=["schemas"])

SCHEMA_MEDIA_TYPE = "application/schema+json"


@cache
def _body() -> bytes:
    return (json.dumps(report_json_schema(), indent=2) + "\n").encode()


@router.get(
    "/schemas/report.json",
    summary="The JSON Schema of report.json",
    response_class=Response,
    responses={200: {"description": "JSON Schema (draft 2020-12) of the report, the same as "
                     "`report` of GET /fits/{id} and GET /fits/{id}/report?format=json.",
                     "content": {SCHEMA_MEDIA_TYPE: {
                         "schema": {"type": "object", "additionalProperties": True},
                         "example": {"$schema": "https://json-schema.org/draft/2020-12/schema",
                                     "$id": "urn:hitchfit:schema:report",
                                     "title": "hitchfit report.json", "type": "object",
                                     "required": ["load_cases", "model", "schema_version",
                                                  "settings"], "properties": {"...": {}}}}}}},
)
def report_schema() -> Response:
    """No API key needed. `schema_version` of the report says which layout a file has."""
    return Response(_body(), media_type=SCHEMA_MEDIA_TYPE)
