"""What the OpenAPI document promises clients generated from it, set once for the whole app.

- **Operation ids** (:data:`OPERATION_IDS`): readable names such as ``upload_run`` and
  ``get_fit_plot`` rather than FastAPI's ``get_plot_fits__fit_id__plots__name__get``. Generated
  clients name their functions after them, so they are part of the API: they are listed here,
  not derived from the Python function names (renaming a function must not rename the API).
- **Media types**: an operation that answers either JSON or text, by its ``format`` parameter,
  lists its text types first. openapi-python-client (and generators like it) parse every answer
  of a status by the first media type they know: reading a JSON body as text always works,
  reading a Markdown body as JSON fails, so text first keeps every format usable from a
  generated client (its JSON form still has its schema in the document).
- **Errors**: every operation declares 500 (an unexpected error, answered as problem details
  with an incident id) besides its own error statuses.

The problem-details content of the error responses comes from ``_problem_openapi`` in
:mod:`app.main`; this module finishes the document it builds (:func:`install_openapi`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute

from app.problems import PROBLEM_MEDIA_TYPE

__all__ = ["BINARY", "OPERATION_IDS", "finish_openapi", "install_openapi", "operation_id"]

OPERATION_IDS: dict[str, str] = {
    # route function name -> operation id
    "upload_run": "upload_run",
    "list_runs": "list_runs",
    "get_run": "get_run",
    "get_run_data": "get_run_data",
    "remove_run": "delete_run",
    "create_fit": "create_fit",
    "list_fits": "list_fits",
    "get_fit": "get_fit",
    "cancel_fit": "cancel_fit",
    "get_report": "get_fit_report",
    "get_plot": "get_fit_plot",
    "create_analysis": "create_analysis",
    "get_analysis": "get_analysis",
    "get_analysis_plot": "get_analysis_plot",
    "list_models": "list_models",
    "health": "get_health",
    "report_schema": "get_report_schema",
    "predict_runs": "predict_runs",
    "export_model": "export_fit_model",
}
"""Route function name -> operation id. A route missing here is named after its function."""

BINARY: dict[str, Any] = {"type": "string", "format": "binary"}
"""Schema of a binary body (the plots)."""

TAGS_ADDED = [{"name": "schemas", "description": "JSON Schemas of the files the service "
               "writes (public, like /openapi.json)."}]


_500_EXAMPLE = {"type": "urn:hitchfit:problem:internal", "title": "Internal Server Error",
                "status": 500, "instance": "/fits",
                "detail": "unexpected server error (incident 3f2a9c1b7d4e); this is a bug in "
                          "hitchfit, please report it with the incident id",
                "incident": "3f2a9c1b7d4e"}


def operation_id(route: APIRoute) -> str:
    """FastAPI's ``generate_unique_id_function``: the route's operation id."""
    return OPERATION_IDS.get(route.name, route.name)


def _is_json(media_type: str) -> bool:
    return media_type == "application/json" or media_type.endswith("+json")


def finish_openapi(schema: dict[str, Any]) -> dict[str, Any]:
    """Order media types, declare 500 everywhere, add the tags (in place; idempotent)."""
    problem_ref = {"$ref": "#/components/schemas/Problem"}
    for path_item in schema.get("paths", {}).values():
        for op in path_item.values():
            responses = op.setdefault("responses", {})
            for response in responses.values():
                content = response.get("content")
                if content and any(m.startswith("text/") for m in content) and any(
                        _is_json(m) for m in content):
                    ordered = sorted(content, key=lambda m: not m.startswith("text/"))
                    response["content"] = {m: content[m] for m in ordered}
            responses.setdefault("500", {
                "description": "Unexpected server error (a bug): `detail` has an incident id "
                               "to report.",
                "content": {PROBLEM_MEDIA_TYPE: {"schema": problem_ref, "example": _500_EXAMPLE}},
            })
    tags = schema.setdefault("tags", [])
    known = {t.get("name") for t in tags}
    tags.extend(t for t in TAGS_ADDED if t["name"] not in known)
    return schema


def install_openapi(app: FastAPI, build: Callable[[FastAPI], dict[str, Any]]) -> None:
    """Make ``app.openapi`` the document ``build(app)`` makes, finished by :func:`finish_openapi`."""

    def openapi() -> dict[str, Any]:
        if not app.openapi_schema:
            app.openapi_schema = finish_openapi(build(app))
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
