"""The FastAPI application: :func:`create_app` and its lifespan.

The lifespan owns everything with a life longer than a request: it creates or migrates the
database (Alembic ``upgrade head``), cleans up after the previous server (:mod:`app.startup`),
and starts and stops the runner (:mod:`app.runner`) and its executor that runs the fits: the
local process pool (:mod:`app.executors.local`), or a Dask cluster
(:mod:`app.executors.dask`) when ``HITCHFIT_DASK_SCHEDULER`` is set.
"""

from __future__ import annotations

import asyncio
import logging
from contextlib import asynccontextmanager
from typing import IO, Any

from fastapi import Depends, FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.utils import get_openapi

from app import __version__
from app.blobs import BlobStore
from app.body_limit import BodySizeLimit
from app.db import make_engine, make_sessionmaker, redacted_url, upgrade_database
from app.dependencies import Services, require_api_key
from app.docs_pages import install_docs_pages
from app.executors.local import LocalExecutor
from app.fit_files import FitFiles
from app.openapi import install_openapi, operation_id
from app.problems import PROBLEM_MEDIA_TYPE, install_problem_handlers
from app.routers import analysis, fits, fitted, health, models, runs, schemas
from app.runner import JobRunner
from app.security_headers import SecurityHeaders
from app.settings import Settings, get_settings
from app.startup import clean_up, hold_sqlite, sweep
from app.store import open_store
from app.worker import WorkerConfig

__all__ = ["create_app"]

log = logging.getLogger("hitchfit.app")

DESCRIPTION = """Fit hitch-force models of a tractor-semitrailer to TruckSim braking runs.

1. Upload runs: `POST /runs` (multipart field `files`: one CSV, MAT or MDF4 (`.mf4`) file, an
   `.erd`+`.bin` pair or a `.vs`+`.vsb` pair; or one `.zip` of many runs, such as a TruckSim
   `Results` folder).
2. Start a fit: `POST /fits` with their ids; it answers 202 with `Location: /fits/{id}`.
3. Poll `GET /fits/{id}` until `status` is `succeeded`, then fetch `GET /fits/{id}/report?format=md`
   and the plots listed in `links.plots`.

Errors are RFC 9457 problem details (`application/problem+json`) whose `detail` says what to
change.
"""

API_KEY_NOTE = """
This server sets `HITCHFIT_API_KEY`: every route but `/health` and the docs needs header
`X-API-Key`.
"""

TAGS = [
    {"name": "runs", "description": "Uploaded TruckSim runs."},
    {"name": "fits", "description": "Fit jobs and their reports."},
    {"name": "analysis", "description": "Load-transfer analysis (no fitting)."},
    {"name": "models", "description": "The hitch-model catalogue."},
    {"name": "health", "description": "Liveness, database and workers."},
]


def _prepare(settings: Settings) -> tuple[Services, IO[bytes] | None]:
    """Blocking start-up work (database, recovery, sweep), done off the event loop; returns
    the services and the SQLite database's lock (held while the server runs)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    url = settings.resolved_database_url
    # Before anything is touched: a second server on one SQLite database is refused.
    sqlite_lock = hold_sqlite(url)
    try:
        engine = make_engine(url)
        upgrade_database(engine)
        factory = make_sessionmaker(engine)
        store = open_store(settings.resolved_store_url, endpoint_url=settings.store_endpoint_url)
        blobs, files = BlobStore(store.child("blobs")), FitFiles(store)
        clean_up(factory, settings.fits_dir, analyses_dir=settings.analyses_dir, blobs=blobs,
                 files=files, sole_server=sqlite_lock is not None,
                 max_attempts=settings.max_attempts, max_age_s=settings.abandoned_after_s)
    except BaseException:
        if sqlite_lock is not None:
            sqlite_lock.close()
        raise
    config = WorkerConfig(database_url=url, data_dir=str(settings.data_dir.resolve()),
                          progress_interval_s=settings.progress_interval_s,
                          fit_time_budget_s=settings.fit_time_budget_s,
                          lease_s=settings.lease_s, store_url=settings.resolved_store_url,
                          store_endpoint_url=settings.store_endpoint_url)
    runner = JobRunner(
        factory, _executor(settings, config),
        lease_s=settings.lease_s, heartbeat_s=settings.heartbeat_s,
        max_attempts=settings.max_attempts,
        sweep=lambda: sweep(factory, settings.fits_dir, analyses_dir=settings.analyses_dir,
                            blobs=blobs, files=files, max_age_s=settings.abandoned_after_s),
        sweep_interval_s=max(60.0, settings.abandoned_after_s / 4))
    log.info("hitchfit %s: database %s, data in %s, store %s, fits on %s, replica %s",
             __version__, redacted_url(url), settings.data_dir.resolve(), store.url,
             runner.executor.where(), runner.owner)
    return Services(settings=settings, engine=engine, factory=factory, blobs=blobs,
                    runner=runner, files=files, store=store), sqlite_lock


def _executor(settings: Settings, config: WorkerConfig):
    """Where fits run: the Dask cluster of ``HITCHFIT_DASK_SCHEDULER``, else local processes."""
    if settings.dask_scheduler:
        from app.executors.dask import DaskExecutor, security_from

        return DaskExecutor(config, settings.dask_scheduler, max_fits=settings.dask_max_fits,
                            security=security_from(settings.dask_tls_ca, settings.dask_tls_cert,
                                                   settings.dask_tls_key))
    return LocalExecutor(config, settings.workers, warm=settings.warm_workers)


def _without_api_key(schema: dict[str, Any]) -> None:
    """Drop the ``X-API-Key`` scheme: a server without a key must not ask clients for one."""
    schemes = schema.get("components", {}).get("securitySchemes", {})
    dropped = {name for name, scheme in schemes.items()
               if scheme.get("type") == "apiKey" and scheme.get("name") == "X-API-Key"}
    for name in dropped:
        del schemes[name]
    if not schemes:
        schema.get("components", {}).pop("securitySchemes", None)
    for path_item in schema.get("paths", {}).values():
        for op in path_item.values():
            security = [req for req in op.get("security", []) if not dropped & set(req)]
            if security:
                op["security"] = security
            else:
                op.pop("security", None)
            responses = op.get("responses", {})
            responses.pop("401", None)


def _problem_openapi(app: FastAPI, settings: Settings) -> dict[str, Any]:
    """The OpenAPI document, with error responses typed ``application/problem+json``, and
    ``X-API-Key`` declared only when the server has a key."""
    if app.openapi_schema:
        return app.openapi_schema
    description = app.description + (API_KEY_NOTE if settings.api_key else "")
    schema = get_openapi(title=app.title, version=app.version, description=description,
                         routes=app.routes, tags=app.openapi_tags)
    if not settings.api_key:
        _without_api_key(schema)
    problem_ref = {"$ref": "#/components/schemas/Problem"}
    for path_item in schema.get("paths", {}).values():
        for op in path_item.values():
            for status, response in op.get("responses", {}).items():
                if not status.isdigit() or int(status) < 400:
                    continue
                content = response.setdefault("content", {})
                json_part = content.pop("application/json", None) or {}
                ref = json_part.get("schema", {}).get("$ref", "")
                if ref.endswith("/HTTPValidationError") or not ref:
                    json_part["schema"] = problem_ref
                if ref.endswith("/Health"):
                    content["application/json"] = json_part
                    continue
                problem = content.setdefault(PROBLEM_MEDIA_TYPE, {})
                problem.setdefault("schema", json_part.get("schema", problem_ref))
    components = schema.get("components", {}).get("schemas", {})
    for unused in ("HTTPValidationError", "ValidationError"):
        components.pop(unused, None)
    app.openapi_schema = schema
    return schema


def create_app(settings: Settings | None = None) -> FastAPI:
    """The hitchfit application.

    Parameters
    ----------
    settings
        Default :func:`app.settings.get_settings` (the environment). Given settings also answer
        the app's ``get_settings`` dependency.
    """
    settings = settings or get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        services, sqlite_lock = await asyncio.to_thread(_prepare, settings)
        await services.runner.start()
        app.state.services = services
        try:
            yield
        finally:
            app.state.services = None
            await services.runner.stop()
            services.engine.dispose()
            if sqlite_lock is not None:
                sqlite_lock.close()

    app = FastAPI(title="hitchfit", version=__version__, description=DESCRIPTION,
                  openapi_tags=TAGS, lifespan=lifespan, generate_unique_id_function=operation_id)
    app.state.services = None
    app.dependency_overrides[get_settings] = lambda: settings
    install_problem_handlers(app)
    install_docs_pages(app)

    protected = [Depends(require_api_key)]
    app.include_router(health.router)
    app.include_router(schemas.router)
    for module in (runs, fits, fitted, analysis, models):
        app.include_router(module.router, dependencies=protected)

    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST", "DELETE"],
                           allow_headers=["X-API-Key", "Idempotency-Key", "Content-Type"],
                           expose_headers=["Location"])
    # Outermost, so an oversize body is refused before anything reads it.
    app.add_middleware(BodySizeLimit, upload_limit=settings.max_upload_bytes,
                       upload_limit_mb=settings.max_upload_mb)
    # Outside even the size limit, so its refusals carry the headers too.
    app.add_middleware(SecurityHeaders, docs_paths=(app.docs_url, app.redoc_url,
                                                    f"{app.docs_url}/oauth2-redirect"))
    install_openapi(app, lambda a: _problem_openapi(a, settings))
    return app
