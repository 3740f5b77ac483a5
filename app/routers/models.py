"""``GET /models``: the hitch-model catalogue with parameter names, units and default bounds."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from app.catalogue import catalogue
from app.dependencies import BlobsDep, SessionDep
from app.problems import RUN_BYTES_LOST_EXAMPLE, problem_responses
from app.run_store import get_rows, rebuild_run
from app.schemas import ModelInfo

router = APIRouter(tags=["models"])


@router.get(
    "/models",
    response_model=list[ModelInfo],
    summary="The hitch-model catalogue",
    responses=problem_responses(401, 409, 422, examples=RUN_BYTES_LOST_EXAMPLE),
)
def list_models(
    session: SessionDep,
    blobs: BlobsDep,
    run_ids: Annotated[list[str] | None, Query(
        description="Runs to compute the data-derived default bounds on (repeat the parameter).",
        max_length=200)] = None,
) -> list[ModelInfo]:
    """Every model of the catalogue: parameters with units and meaning, which channels it reads,
    its options, and its default search bounds for the runs named in `run_ids`."""
    runs = None
    if run_ids:
        runs = [rebuild_run(row, blobs)
                for row in get_rows(session, run_ids, hint="GET /runs lists the runs")]
    return [ModelInfo(**m) for m in catalogue(runs)]
