"""``GET /health``: liveness, database and workers (no API key needed)."""

from __future__ import annotations

import logging

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from app import __version__
from app.db import current_revision
from app.dependencies import ServicesDep
from app.schemas import Health

router = APIRouter(tags=["health"])
log = logging.getLogger("hitchfit.app")


@router.get(
    "/health",
    response_model=Health,
    summary="Liveness, database and worker status",
    responses={503: {"model": Health, "description": "The database is unreachable or the worker "
                     "pool is down."}},
)
def health(services: ServicesDep) -> JSONResponse:
    """`status` is `ok` when the database answers and the worker pool runs (on a Dask cluster:
    the scheduler answers, workers are connected and run the same versions); 503 otherwise.
    `executor` says where fits run."""
    engine = services.engine
    database = {"ok": True, "backend": engine.dialect.name, "revision": None, "error": None}
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        database["revision"] = current_revision(engine)
    except Exception as exc:
        database.update(ok=False, error=f"{type(exc).__name__}: {exc}"[:500])
    try:
        workers = services.runner.status()
    except Exception:
        workers = {"ok": False, "configured": services.runner.workers, "running": 0, "queued": 0,
                   "pool": "stopped"}
    try:
        executor = services.runner.executor_status()
    except Exception as exc:
        executor = None
        log.warning("could not describe the executor: %s", exc)
    ok = database["ok"] and workers["ok"]
    body = Health(status="ok" if ok else "degraded", version=__version__, database=database,
                  workers=workers, executor=executor)
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if ok else 503)
