"""``GET /health``: liveness, database, workers and storage (no API key needed)."""

from __future__ import annotations

import logging
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from sqlalchemy import text

from app import __version__
from app.db import current_revision
from app.dependencies import ServicesDep
from app.schemas import Health
from app.storage import database_file, probe

router = APIRouter(tags=["health"])
log = logging.getLogger("hitchfit.app")


@router.get(
    "/health",
    response_model=Health,
    summary="Liveness, database, worker and storage status",
    responses={503: {"model": Health, "description": "The database is unreachable or the worker "
                     "pool is down."}},
)
def health(services: ServicesDep) -> JSONResponse:
    """`status` is `ok` when the database answers, the worker pool runs (on a Dask cluster: the
    scheduler answers, workers are connected and run the same versions) and the storage takes
    writes. A database that does not answer or a pool that is down is a 503; storage that cannot
    take writes (full or read-only disk) is `degraded` with a 200 and its free space.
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
    storage = _storage(services)
    ok = database["ok"] and workers["ok"]
    body = Health(status="ok" if ok and storage["ok"] else "degraded", version=__version__,
                  database=database, workers=workers, storage=storage, executor=executor)
    # A full or read-only disk is degraded but alive: an orchestrator restarting the server
    # for it would only lose the fits it is running.
    return JSONResponse(body.model_dump(mode="json"), status_code=200 if ok else 503)


def _storage(services) -> dict:
    from app.store import LocalStore
    from app.store import probe as probe_store

    data_dir = Path(services.settings.data_dir).resolve()
    out = {"data_dir": probe(data_dir), "database_dir": None}
    db_file = database_file(services.engine)
    if db_file is not None and db_file.resolve().parent != data_dir:
        out["database_dir"] = probe(db_file.resolve().parent)
    store = services.store
    out["store"] = None
    if store is not None and (not isinstance(store, LocalStore)
                              or store.root.resolve() != data_dir):
        out["store"] = probe_store(store)
    out["ok"] = all(d["writable"] for d in (out["data_dir"], out["database_dir"], out["store"])
                    if d)
    return out
