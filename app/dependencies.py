"""Dependencies of the routes, as ``Annotated`` aliases (FastAPI's "Bigger Applications" layout).

The lifespan puts the process's services (engine, session factory, blob store, job runner) on
``app.state.services``; the aliases here hand them to routes, so tests can override any one.
"""

from __future__ import annotations

import hmac
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Query, Request, Security
from fastapi.security import APIKeyHeader
from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.blobs import BlobStore
from app.fit_files import FitFiles
from app.problems import ProblemError
from app.runner import JobRunner
from app.settings import Settings, get_settings
from app.signing import valid_plot_signature
from app.store import Store

__all__ = [
    "BlobsDep",
    "PageLimit",
    "PageOffset",
    "RunnerDep",
    "Services",
    "ServicesDep",
    "SessionDep",
    "SettingsDep",
    "require_api_key",
    "require_json",
]


@dataclass
class Services:
    settings: Settings
    engine: Engine
    factory: sessionmaker[Session]
    blobs: BlobStore
    runner: JobRunner
    files: FitFiles
    """The fits' files in the store (reports, plot data, plots)."""
    store: Store | None = None
    """The store (``HITCHFIT_STORE_URL``) itself."""


def get_services(request: Request) -> Services:
    services = getattr(request.app.state, "services", None)
    if services is None:
        raise ProblemError(503, "the service is starting or stopping; retry in a moment",
                           kind="unavailable")
    return services


ServicesDep = Annotated[Services, Depends(get_services)]
SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_session(services: ServicesDep) -> Iterator[Session]:
    with services.factory() as session:
        yield session


def get_blobs(services: ServicesDep) -> BlobStore:
    return services.blobs


def get_runner(services: ServicesDep) -> JobRunner:
    return services.runner


SessionDep = Annotated[Session, Depends(get_session)]
BlobsDep = Annotated[BlobStore, Depends(get_blobs)]
RunnerDep = Annotated[JobRunner, Depends(get_runner)]

# Paging of the list routes (GET /runs, GET /fits).
PageLimit = Annotated[int, Query(ge=1, le=1000, description="Most items to return.")]
PageOffset = Annotated[int, Query(ge=0, le=10**9, description="Items to skip, for paging.")]

api_key_header = APIKeyHeader(
    name="X-API-Key", auto_error=False,
    description="Needed on every route but /health and the docs when the server sets "
    "HITCHFIT_API_KEY.",
)


def require_api_key(request: Request, settings: SettingsDep,
                    supplied: Annotated[str | None, Security(api_key_header)] = None) -> None:
    """401 unless the server has no API key or the request carries the right one (or, for a GET
    of a plot, the signed link the HTML report gave it: :mod:`app.signing`)."""
    expected = settings.api_key.get_secret_value() if settings.api_key else None
    if not expected:
        return
    if not supplied and request.method in ("GET", "HEAD") and valid_plot_signature(
            expected, request.url.path, request.query_params.get("exp"),
            request.query_params.get("sig")):
        return
    if not supplied:
        raise ProblemError(401, "this server needs an API key: send it in header X-API-Key",
                           kind="unauthorized")
    if not hmac.compare_digest(supplied.encode(), expected.encode()):
        raise ProblemError(401, "wrong API key in header X-API-Key", kind="unauthorized")


def require_json(request: Request) -> None:
    """415 for a JSON route sent without a JSON content type (FastAPI then reads the body as
    bytes, and its answer would be a puzzling "Input should be a valid dictionary")."""
    media = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media != "application/json" and not media.endswith("+json"):
        raise ProblemError(415, f"send the request body as JSON with Content-Type: "
                           f"application/json, not {media or 'no content type'}: e.g. curl -H "
                           "'Content-Type: application/json' -d '{\"run_ids\": [...]}'",
                           kind="unsupported-media-type")
