"""``GET /models``: the hitch-model catalogue with parameter names, units and default bounds."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import select

from app.dependencies import BlobsDep, SessionDep
from app.problems import RUN_BYTES_LOST_EXAMPLE, ProblemError, problem_responses
from app.run_store import rebuild_run
from app.schemas import ModelInfo, ModelParameter
from app.tables import RunRow
from model.errors import RunFormatError
from model.hitch import MODELS, get_model

router = APIRouter(tags=["models"])

BOUNDS_RULE = ("data-derived and sign-free: for each linear coefficient ±10 rms(F_xh) / "
               "rms(its regressor) over the runs fitted; nonlinear parameters have model-specific "
               "ranges. Pass ?run_ids= to see the numbers for your runs.")


def catalogue(runs=None) -> list[ModelInfo]:
    out = []
    for name in sorted(MODELS):
        model = get_model(name)
        bounds = None
        if runs:
            try:
                lo, hi = model.default_bounds(runs)
                bounds = {p: (float(a), float(b)) for p, a, b in zip(model.param_names, lo, hi,
                                                                      strict=True)}
            except (RunFormatError, ValueError, NotImplementedError):
                bounds = None  # the runs lack a channel this model needs
        out.append(ModelInfo(
            name=name,
            description=model.description,
            is_linear=model.is_linear,
            required_channels=list(model.required_roles()),
            options=dict(model.options()),
            parameters=[ModelParameter(name=p.name, unit=p.unit, description=p.description,
                                       linear=p.linear,
                                       default_bounds=bounds.get(p.name) if bounds else None)
                        for p in model.parameters],
            default_bounds_rule=BOUNDS_RULE,
        ))
    return out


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
        rows = {r.id: r for r in session.scalars(select(RunRow).where(RunRow.id.in_(run_ids)))}
        missing = [i for i in run_ids if i not in rows]
        if missing:
            raise ProblemError(422, f"no run(s) {', '.join(missing)}; GET /runs lists the runs",
                               kind="unknown-run", run_ids=missing)
        runs = [rebuild_run(rows[i], blobs) for i in run_ids]
    return catalogue(runs)
