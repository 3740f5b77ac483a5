"""Errors as RFC 9457 problem details (``application/problem+json``).

Every error the service returns is a :class:`Problem` whose ``detail`` tells the caller what to
change. Routes raise :class:`ProblemError`; the layers below raise their own errors
(:mod:`app.errors`, ``optim.options.FitRequestError``, ``model.errors.RunFormatError``), which
:func:`domain_problem` alone maps to problems (status, type, title). The handlers here also turn
framework errors (unknown route, validation, malformed body) and, as a last resort, unexpected
exceptions into problems, so no caller ever sees a bare traceback.
"""

from __future__ import annotations

import http
import logging
import uuid
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from app import errors
from app.store import StoreError
from model.errors import RunFormatError
from model.formats.zipped import UnsafeZipError, ZipLimitError, ZipRefusedError
from optim.result import FitInputError

__all__ = [
    "JSON_BODY_EXAMPLES",
    "RUN_BYTES_LOST_EXAMPLE",
    "PROBLEM_MEDIA_TYPE",
    "Problem",
    "ProblemError",
    "domain_problem",
    "install_problem_handlers",
    "problem_response",
    "problem_responses",
    "run_format_problem",
]

log = logging.getLogger("hitchfit.app")

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:hitchfit:problem:"


class Problem(BaseModel):
    """RFC 9457 problem details, plus the extension members hitchfit adds where they help."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"additionalProperties": True})

    type: str = Field("about:blank", description="URI naming the kind of problem.")
    title: str = Field(..., description="Short summary of the kind of problem.")
    status: int = Field(..., description="The HTTP status code.")
    detail: str | None = Field(None, description="What went wrong and what to change.")
    instance: str | None = Field(None, description="The request path the problem arose on.")


class ProblemError(Exception):
    """Raise from a route to answer with a problem.

    Parameters
    ----------
    status
        HTTP status.
    detail
        What is wrong and what the caller should change.
    kind
        Short slug, becomes ``type`` ``urn:hitchfit:problem:<kind>``.
    title
        Defaults to the status phrase.
    headers
        Extra response headers.
    extensions
        Extension members (``file``, ``location``, ``cap``, ``limit``, ...).
    """

    def __init__(self, status: int, detail: str, *, kind: str | None = None,
                 title: str | None = None, headers: dict[str, str] | None = None,
                 **extensions: Any):
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.kind = kind
        self.title = title or _phrase(status)
        self.headers = headers
        self.extensions = extensions


def _phrase(status: int) -> str:
    try:
        return http.HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def problem_response(status: int, detail: str | None, *, kind: str | None = None,
                     title: str | None = None, instance: str | None = None,
                     headers: dict[str, str] | None = None, **extensions: Any) -> JSONResponse:
    body: dict[str, Any] = {
        "type": f"{TYPE_PREFIX}{kind}" if kind else "about:blank",
        "title": title or _phrase(status),
        "status": status,
        "detail": detail,
    }
    if instance:
        body["instance"] = instance
    body.update({k: v for k, v in extensions.items() if v is not None})
    return JSONResponse(body, status_code=status, media_type=PROBLEM_MEDIA_TYPE, headers=headers)


def run_format_problem(exc: RunFormatError, *, status: int = 422) -> ProblemError:
    """The problem for a file that cannot be read or used: names the file and where."""
    where = ", ".join(p for p in (exc.source, exc.location) if p)
    detail = f"{where}: {exc.message}" if where else exc.message
    return ProblemError(status, detail, kind="run-format", title="Unusable run file",
                        file=exc.source, location=exc.location)


# status, type slug and title of each error of the layers below.
_DOMAIN: list[tuple[type[Exception], int, str, str | None]] = [
    (errors.NotFound, 404, "not-found", None),
    (errors.Conflict, 409, "conflict", None),
    (errors.RunBytesLost, 409, "run-bytes-lost", "Stored run bytes lost"),
    (errors.StoredBytesDamaged, 409, "stored-bytes-damaged", "Stored bytes damaged"),
    (errors.UploadRejected, 422, "upload", None),
    (errors.UnknownChannel, 422, "unknown-channel", None),
    (errors.UnknownRuns, 422, "unknown-run", None),
    (errors.OverCap, 422, "request-cap", "Request over a cap"),
    (errors.IdempotencyKeyReused, 422, "idempotency-key-reused", None),
    (errors.StoreUnavailable, 503, "unavailable", "Cannot record"),
    (errors.StorageFull, 507, "insufficient-storage", "Insufficient storage"),
]


# Which setting or fixed limit each ZipLimitError.limit is.
_ZIP_LIMITS = {
    "unzipped_bytes": ("HITCHFIT_MAX_UNZIPPED_MB", "raise HITCHFIT_MAX_UNZIPPED_MB on the server "
                       "or upload the runs in several zips"),
    "members": ("zip-members", "upload the runs in several zips"),
    "ratio": ("zip-compression-ratio", "a run file does not compress that much: zip the run "
              "files themselves"),
}


def zip_problem(exc: ZipRefusedError) -> ProblemError:
    """A zip refused as a whole: 413 over a limit (naming it), 422 for an unsafe member."""
    base = run_format_problem(exc)
    if isinstance(exc, ZipLimitError):
        limit, advice = _ZIP_LIMITS.get(exc.limit, (exc.limit, "split the zip"))
        return ProblemError(413, f"{base.detail}; nothing was stored: {advice}",
                            kind="zip-limit", title="Zip over a limit", file=exc.source,
                            location=exc.location, limit=limit, allowed=exc.allowed,
                            found=exc.found)
    return ProblemError(422, base.detail, kind="unsafe-zip", title="Unsafe zip",
                        file=exc.source, location=exc.location)


def domain_problem(exc: Exception) -> ProblemError:
    """The problem for an error of the layers below the routes (see the module docstring)."""
    # Before RunFormatError, which they subclass.
    if isinstance(exc, ZipRefusedError) and isinstance(exc, UnsafeZipError | ZipLimitError):
        return zip_problem(exc)
    if isinstance(exc, RunFormatError):
        return run_format_problem(exc)
    for cls, status, kind, title in _DOMAIN:
        if isinstance(exc, cls):
            return ProblemError(status, str(exc), kind=kind, title=title, **exc.details)
    if isinstance(exc, FitInputError):
        kind = getattr(exc, "kind", None) or "fit-request"
        details = dict(getattr(exc, "details", {}))
        extensions: dict[str, Any] = {"field": getattr(exc, "field", None)}
        if kind == "missing-channel":
            extensions.update(run_id=details.get("source"), roles=details.get("roles"))
        return ProblemError(422, str(exc), kind=kind, **extensions)
    raise TypeError(f"no problem for {type(exc).__name__}") from exc


def _loc_text(loc: Any) -> str:
    parts = [str(p) for p in loc if p not in ("body",)] or [str(p) for p in loc]
    return ".".join(parts)


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route answers on the request's path. Routes are split per method, and
    the router's own 405 names only the first route it tried; asking every route about every
    method finds them all."""
    methods = []
    for method in _METHODS:
        scope = {**request.scope, "method": method}
        if any(route.matches(scope)[0] is Match.FULL for route in request.app.router.routes):
            methods.append(method)
    return methods


def install_problem_handlers(app: FastAPI) -> None:
    """Register the handlers that make every error a problem."""

    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(exc.status, exc.detail, kind=exc.kind, title=exc.title,
                                instance=request.url.path, headers=exc.headers, **exc.extensions)

    async def _domain(request: Request, exc: Exception) -> JSONResponse:
        return await _problem(request, domain_problem(exc))

    for cls in (RunFormatError, FitInputError, errors.AppError):
        app.add_exception_handler(cls, _domain)

    @app.exception_handler(StoreError)
    async def _store(request: Request, exc: StoreError) -> JSONResponse:
        # The bucket or shared directory is away: nothing the request can change.
        return problem_response(503, f"{exc}; retry when the store answers (see GET /health)",
                                kind="store-unavailable", title="Store unavailable",
                                instance=request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and detail == "Not Found":
            detail = f"no route {request.url.path}; the routes are listed at /docs"
        elif exc.status_code == 405:
            allowed = allowed_methods(request)
            detail = (f"{request.method} is not allowed on {request.url.path}; allowed: "
                      f"{', '.join(allowed)} (see /docs)")
            return problem_response(405, detail, instance=request.url.path,
                                    headers={"Allow": ", ".join(allowed)})
        elif exc.status_code == 400 and "parsing the body" in detail:
            detail = ("the request body could not be parsed: send multipart/form-data for "
                      "uploads and a JSON object (Content-Type: application/json) elsewhere")
        return problem_response(exc.status_code, detail, instance=request.url.path,
                                headers=getattr(exc, "headers", None))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = []
        for err in exc.errors():
            loc = _loc_text(err.get("loc", ()))
            msg = err.get("msg", "")
            if err.get("type") == "extra_forbidden":
                msg = "unknown field (check its spelling; /docs lists the fields of this request)"
            elif err.get("type") == "missing":
                msg = "required field missing"
            errors.append({"loc": loc, "msg": msg, "type": err.get("type", "")})
        detail = "; ".join(f"{e['loc']}: {e['msg']}" for e in errors) or "invalid request"
        return problem_response(422, f"invalid request: {detail}", kind="request-validation",
                                title="Invalid request", instance=request.url.path, errors=errors)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        incident = uuid.uuid4().hex[:12]
        log.exception("unexpected error on %s %s (incident %s)", request.method,
                      request.url.path, incident)
        return problem_response(500, f"unexpected server error (incident {incident}); this is a "
                                "bug in hitchfit, please report it with the incident id",
                                kind="internal", instance=request.url.path, incident=incident,
                                # this answer leaves outside app.security_headers: say it here
                                headers={"X-Content-Type-Options": "nosniff"})


_DESCRIPTIONS = {
    400: "Malformed request body.",
    401: "Missing or wrong API key (header `X-API-Key`), when the server has one configured.",
    404: "No such resource.",
    409: "Conflicts with the resource's current state.",
    413: "The request body is over its limit: `HITCHFIT_MAX_UPLOAD_MB` for an upload, 1 MiB for "
         "a JSON body; or an uploaded zip is over one of its limits (`limit` names it).",
    415: "Wrong content type.",
    422: "The request cannot be used as sent; `detail` says what to change.",
    503: "A dependency (the database) is unavailable.",
    507: "The data directory's (or the SQLite database's) disk is full or read-only: nothing "
         "was stored; `directory` names it, `free_bytes` is its free space.",
}

_EXAMPLES: dict[int, dict[str, Any]] = {
    400: {"detail": "the request body could not be parsed: send multipart/form-data for uploads "
                    "and a JSON object (Content-Type: application/json) elsewhere"},
    401: {"detail": "this server needs an API key: send it in header X-API-Key"},
    404: {"type": f"{TYPE_PREFIX}not-found", "detail": "no run 4f1c0b2a9d7e4e35a1f6c3b8d2e0a9f1"},
    409: {"type": f"{TYPE_PREFIX}conflict",
          "detail": "run 4f1c... is used by fit 9a2b... which is running; cancel it "
                    "(DELETE /fits/9a2b...) or wait for it to finish"},
    413: {"type": f"{TYPE_PREFIX}too-large",
          "detail": "the request body is 120.0 MB, over the limit of 100 MB for one upload "
                    "(HITCHFIT_MAX_UPLOAD_MB); upload a smaller file (fewer channels, a longer "
                    "output interval) or raise the limit",
          "limit": "HITCHFIT_MAX_UPLOAD_MB"},
    415: {"type": f"{TYPE_PREFIX}unsupported-media-type",
          "detail": "send the run files as multipart/form-data (field 'files'), not application/json"},
    422: {"type": f"{TYPE_PREFIX}run-format", "title": "Unusable run file",
          "detail": "BR10060.csv, line 7: ragged row: 12 values where the header names 14 columns",
          "file": "BR10060.csv", "location": "line 7"},
    503: {"detail": "the database is not reachable"},
    507: {"type": f"{TYPE_PREFIX}insufficient-storage", "title": "Insufficient storage",
          "detail": "the run's file could not be written to /srv/hitchfit-data/blobs: the disk "
                    "is full (No space left on device); nothing was stored. Free space on the "
                    "file system of /srv/hitchfit-data/blobs (or move the data directory, "
                    "HITCHFIT_DATA_DIR, to a larger one), then retry",
          "directory": "/srv/hitchfit-data/blobs", "free_bytes": 0},
}

JSON_BODY_EXAMPLES: dict[int, dict[str, Any]] = {
    413: {"type": f"{TYPE_PREFIX}too-large", "instance": "/fits",
          "detail": "the request body is 2.0 MB, over the limit of 1024 KiB for a JSON request "
                    "body; send fewer items per request", "limit": "json-body"},
    415: {"type": f"{TYPE_PREFIX}unsupported-media-type", "instance": "/fits",
          "detail": "send the request body as JSON with Content-Type: application/json, not "
                    "application/x-www-form-urlencoded"},
    422: {"type": f"{TYPE_PREFIX}request-cap", "title": "Request over a cap", "instance": "/fits",
          "detail": "250 runs in one fit, over the cap of 200 (HITCHFIT_MAX_RUNS_PER_FIT); split "
                    "the fit by load case", "cap": "HITCHFIT_MAX_RUNS_PER_FIT", "limit": 200,
          "requested": 250},
}
"""``examples=`` of :func:`problem_responses` for the routes whose body is JSON."""

RUN_BYTES_LOST_EXAMPLE: dict[int, dict[str, Any]] = {
    409: {"type": f"{TYPE_PREFIX}run-bytes-lost", "title": "Stored run bytes lost",
          "detail": "the stored bytes of run 4f1c... (BR20080) are missing from the server's data "
                    "directory (file BR20080.csv); upload BR20080.csv again to restore them, or "
                    "delete the run (DELETE /runs/4f1c...)",
          "run_id": "4f1c0b2a9d7e4e35a1f6c3b8d2e0a9f1", "file": "BR20080.csv"},
}
"""``examples=`` for the routes that read runs back from their stored bytes."""


def problem_responses(*statuses: int, examples: dict[int, dict[str, Any]] | None = None,
                      ) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for error statuses, documented as problem details.

    ``examples`` replaces the default example members of a status (for a route whose problem of
    that status reads differently).
    """
    out: dict[int | str, dict[str, Any]] = {}
    for status in statuses:
        example = {"type": "about:blank", "title": _phrase(status), "status": status,
                   "instance": "/runs"}
        example.update((examples or {}).get(status)
                       or _EXAMPLES.get(status, {"detail": _phrase(status)}))
        example["status"] = status
        out[status] = {
            "model": Problem,
            "description": _DESCRIPTIONS.get(status, _phrase(status)),
            "content": {PROBLEM_MEDIA_TYPE: {"example": example}},
        }
    return out
