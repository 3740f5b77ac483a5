"""``/fits``: start fit jobs, poll them, cancel them, fetch their reports and plots."""

from __future__ import annotations

import hashlib
import json
import re
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Header, Path, Query, Response
from fastapi.responses import FileResponse, JSONResponse

from app import fit_request, fit_store, plot_cache, run_store
from app.dependencies import (
    PageLimit,
    PageOffset,
    RunnerDep,
    ServicesDep,
    SessionDep,
    SettingsDep,
    require_json,
)
from app.openapi import BINARY
from app.problems import JSON_BODY_EXAMPLES, ProblemError, problem_responses
from app.schemas import FitOut, FitReport, FitRequest, FitStatus
from app.security_headers import content_disposition
from app.signing import sign_report_links
from app.tables import FitRow

router = APIRouter(prefix="/fits", tags=["fits"])

FitId = Annotated[str, Path(description="Fit id (from POST /fits).", max_length=64)]

REPORT_FILES = {
    "json": ("report.json", "application/json"),
    "md": ("report.md", "text/markdown; charset=utf-8"),
    "html": ("report.html", "text/html; charset=utf-8"),
    "csv": ("runs.csv", "text/csv; charset=utf-8"),
}
REPORT_EXAMPLE = {
    "schema_version": 1, "model": "velocity", "settings": {"model": "velocity", "particles": 40,
                                                           "iterations": 200, "restarts": 3},
    "load_cases": [{
        "payload_kg": 20000.0, "runs": ["BR20060", "BR20080", "BR20100"], "model": "velocity",
        "parameters": {"A21": 180.0, "A22": 22000.0, "A23": 2.5, "B24": 0.08, "C25": 2500.0,
                       "O_ff": 400.0},
        "std_errors": {"A21": 3.1, "A22": 410.0, "A23": 0.04, "B24": 0.002, "C25": 35.0,
                       "O_ff": 12.0},
        "correlation": {"A21": {"A22": -0.42}}, "cost_rms_N": 1530.2,
        "oracle_cost_rms_N": 1530.1, "oracle_gap_pct": 0.0065, "n_samples": 1443,
        "pso": {"particles": 40, "iterations_run": 412, "restarts": 3, "seed": 0},
        "per_run": [{"name": "BR20080", "speed_kmh": 80.0, "rms_model_N": 41234.5,
                     "rms_reference_N": 41190.2, "rms_error_pct": 0.107, "rmse_N": 1502.3,
                     "nrmse_pct": 3.65, "r2": 0.9987, "max_abs_error_N": 4210.0}]}],
}
"""An abridged report.json (the docs' example of ``?format=json``; valid against its schema)."""

_PLOT_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,200}\.(png|svg)$")


def fit_out(row: FitRow, *, with_report: bool = True) -> FitOut:
    links = {"self": f"/fits/{row.id}", "report": {}, "plots": []}
    if row.status == "succeeded":
        names = set(row.artifacts or [])
        links["report"] = {fmt: f"/fits/{row.id}/report?format={fmt}"
                           for fmt, (fname, _) in REPORT_FILES.items() if fname in names}
        links["plots"] = [f"/fits/{row.id}/{n}" for n in sorted(names) if n.startswith("plots/")]
    return FitOut(
        id=row.id, status=row.status, progress=min(1.0, max(0.0, row.progress or 0.0)),
        best_cost_rms_N=row.best_cost_rms_N, error=row.error, created_at=row.created_at,
        started_at=row.started_at, finished_at=row.finished_at,
        report=row.report if with_report and row.status == "succeeded" else None,
        run_ids=list(row.run_ids),
        request=dict(row.request), cancel_requested=bool(row.cancel_requested),
        progress_detail=row.progress_detail, links=links,
    )


def _accepted(row: FitRow, status_code: int = 202) -> JSONResponse:
    return JSONResponse(fit_out(row).model_dump(mode="json"), status_code=status_code,
                        headers={"Location": f"/fits/{row.id}"})


_CREATE_DOC = """Queue a fit of the runs `run_ids` (one fit per load case, all its speeds
together). Answers 202 at once with `Location: /fits/{id}`; poll that until `status` is
`succeeded` (then `report` holds the report) or `failed` (then `error` says why).

An `Idempotency-Key` header makes retries safe: the same key with the same body returns the fit
it created the first time; the same key with another body is a 422.

Caps (422, naming the cap): particles x iterations x restarts x samples
(`HITCHFIT_MAX_FIT_WORK`), swarm size, iterations and restarts, runs per fit.
"""


@router.post(
    "",
    status_code=202,
    dependencies=[Depends(require_json)],
    response_model=FitOut,
    summary="Start a fit",
    description=_CREATE_DOC,
    responses={202: {"description": "Queued; `Location` is the fit.",
                     "headers": {"Location": {"description": "/fits/{id}",
                                              "schema": {"type": "string"}}}},
               **problem_responses(400, 401, 409, 413, 415, 422, examples={
                   **JSON_BODY_EXAMPLES,
                   409: {"type": "urn:hitchfit:problem:conflict", "detail": "a run of this fit was "
                         "deleted while the fit was being created; upload it again"}})},
)
def create_fit(
    body: FitRequest,
    services: ServicesDep,
    runner: RunnerDep,
    settings: SettingsDep,
    idempotency_key: Annotated[str | None, Header(
        alias="Idempotency-Key", max_length=255,
        description="Any unique string (e.g. a UUID); retries with the same key and body return "
        "the same fit.")] = None,
) -> JSONResponse:
    request = body.model_dump(mode="json")
    digest = hashlib.sha256(json.dumps(request, sort_keys=True).encode()).hexdigest()
    fit_request.check_run_count(body.run_ids, settings)
    with services.factory() as session:
        if idempotency_key:
            existing = fit_store.find_by_idempotency_key(session, idempotency_key)
            if existing is not None:
                return _accepted(fit_store.replay(existing, digest, idempotency_key))
        rows = run_store.rows_by_id(session, body.run_ids)
    options = fit_request.prepare(request, rows, settings)
    row = fit_store.create(services.factory, request=request, options=options.to_dict(),
                           run_ids=body.run_ids, digest=digest, idempotency_key=idempotency_key)
    runner.wake()
    return _accepted(row)


@router.get(
    "",
    response_model=list[FitOut],
    summary="List fits",
    responses=problem_responses(401, 422),
)
def list_fits(
    session: SessionDep,
    status: Annotated[FitStatus | None, Query(description="Only fits in this state.")] = None,
    limit: PageLimit = 100,
    offset: PageOffset = 0,
) -> list[FitOut]:
    """Fits, newest first (reports left out: fetch one fit for its report)."""
    return [fit_out(row, with_report=False)
            for row in fit_store.list_fits(session, status=status, limit=limit, offset=offset)]


@router.get(
    "/{fit_id}",
    response_model=FitOut,
    summary="A fit: status, progress and, once succeeded, its report",
    responses=problem_responses(401, 404, 422),
)
def get_fit(fit_id: FitId, session: SessionDep) -> FitOut:
    return fit_out(fit_store.get(session, fit_id))


@router.delete(
    "/{fit_id}",
    response_model=FitOut,
    summary="Cancel a fit",
    responses={200: {"description": "Cancelled (it was queued, or already cancelled)."},
               202: {"model": FitOut, "description": "Cancellation requested: the running fit "
                     "stops within a PSO iteration; poll until `status` is `cancelled`."},
               **problem_responses(401, 404, 409, 422)},
)
def cancel_fit(fit_id: FitId, services: ServicesDep) -> JSONResponse:
    row, outcome = fit_store.cancel(services.factory, fit_id)
    return JSONResponse(fit_out(row).model_dump(mode="json"),
                        status_code=202 if outcome == "cancelling" else 200)


def _require_succeeded(row: FitRow) -> None:
    if row.status == "succeeded":
        return
    if row.status in ("queued", "running"):
        raise ProblemError(409, f"fit {row.id} is {row.status} ({row.progress:.0%} done); poll "
                           f"GET /fits/{row.id} until its status is succeeded", kind="not-ready",
                           fit_status=row.status)
    raise ProblemError(409, f"fit {row.id} {row.status} and has no report"
                       + (f": {row.error}" if row.error else ""), kind="no-report",
                       fit_status=row.status)


def _artifact(services: ServicesDep, row: FitRow, relative: str) -> bytes | None:
    """A file of the fit's from the store, checked against its sha256 (``None``: not there)."""
    if relative not in set(row.artifacts or []):
        return None
    return services.files.read(services.factory, row.id, relative)


@router.get(
    "/{fit_id}/report",
    summary="A fit's report as JSON, Markdown, HTML or CSV",
    response_class=Response,
    responses={200: {"description": "report.json, report.md, report.html (its plots link to "
                                    "/fits/{id}/plots/...) or runs.csv (the per-run table).",
                     "model": FitReport,
                     "content": {
                         "text/markdown": {"schema": {"type": "string"},
                                           "example": "# hitchfit report: velocity\n..."},
                         "text/html": {"schema": {"type": "string"},
                                       "example": "<!DOCTYPE html>\n<html lang=\"en\">..."},
                         "text/csv": {"schema": {"type": "string"}, "example":
                                      "payload_kg,run,speed_kmh,model,rms_model_N,...\n"
                                      "20000.0,BR20080,80.0,velocity,41234.5,...\n"},
                         "application/json": {"example": REPORT_EXAMPLE},
                     }},
               **problem_responses(401, 404, 409, 422)},
)
def get_report(
    fit_id: FitId,
    session: SessionDep,
    services: ServicesDep,
    settings: SettingsDep,
    fmt: Annotated[Literal["json", "md", "html", "csv"], Query(alias="format")] = "json",
) -> Response:
    row = fit_store.get(session, fit_id)
    _require_succeeded(row)
    fname, media = REPORT_FILES[fmt]
    content = _artifact(services, row, fname)
    saved_as = {"Content-Disposition": content_disposition(f"hitchfit-{row.id}-{fname}")}
    if content is None:
        if fmt == "json" and row.report is not None:
            return JSONResponse(row.report, headers=saved_as)
        raise ProblemError(404, f"fit {fit_id} has no {fname} (its report files are gone from "
                           "the store); fit again", kind="not-found")
    if fmt == "html" and settings.api_key:
        # the browser fetches the images without the key header: sign their links
        html = sign_report_links(content.decode("utf-8"), fit_id,
                                 settings.api_key.get_secret_value())
        return Response(html, media_type=media, headers=saved_as)
    return Response(content, media_type=media, headers=saved_as)


@router.get(
    "/{fit_id}/plots/{name}",
    summary="A plot of a fit's report (PNG or SVG)",
    description="Every plot in the fit's `links.plots` can be fetched; each is drawn when it is "
    "first asked for (a request for a plot being drawn waits for it) and kept. The response to "
    "the request that drew it has a `Server-Timing: draw;dur=<ms>` header.",
    response_class=Response,
    responses={200: {"description": "The plot.", "content": {"image/png": {"schema": BINARY},
                                                            "image/svg+xml": {"schema": BINARY}}},
               **problem_responses(401, 404, 409, 422)},
)
def get_plot(
    fit_id: FitId,
    services: ServicesDep,
    settings: SettingsDep,
    name: Annotated[str, Path(description="File name from the fit's `links.plots`, e.g. "
                              "`fit_20000kg.png`; `.svg` for the vector version.",
                              max_length=200, examples=["fit_20000kg.png"])],
) -> Response:
    # A plain function: FastAPI runs it in its thread pool, so a draw never blocks the event
    # loop. The session is closed before drawing, holding no database connection meanwhile.
    with services.factory() as session:
        row = fit_store.get(session, fit_id)
        _require_succeeded(row)
        artifacts = set(row.artifacts or [])
    if not _PLOT_NAME.match(name) or f"plots/{name}" not in artifacts:
        have = [n.removeprefix("plots/") for n in artifacts if n.startswith("plots/")]
        raise ProblemError(404, f"fit {fit_id} has no plot {name!r}; it has: "
                           f"{', '.join(sorted(have)) or 'none'}", kind="not-found")
    plot = plot_cache.plot_file(plot_cache.StoredFit(services.files, services.factory, row.id),
                                name, abandoned_after_s=settings.abandoned_after_s)
    media = "image/svg+xml" if name.endswith(".svg") else "image/png"
    headers = {"Content-Disposition": content_disposition(f"hitchfit-{row.id}-{name}")}
    if plot.drawn_s is not None:
        headers["Server-Timing"] = f"draw;dur={plot.drawn_s * 1e3:.1f}"
    if plot.content is not None:
        return Response(plot.content, media_type=media, headers=headers)
    return FileResponse(plot.path, media_type=media, headers=headers)
