"""``/fits``: start fit jobs, poll them, cancel them, fetch their reports and plots."""

from __future__ import annotations

import hashlib
import json
import re
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Header, Path, Query, Response
from fastapi.responses import FileResponse, JSONResponse
from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import defer

from app.dependencies import (
    PageLimit,
    PageOffset,
    RunnerDep,
    ServicesDep,
    SessionDep,
    SettingsDep,
    require_json,
)
from app.jobs import fit_option_defaults
from app.problems import JSON_BODY_EXAMPLES, ProblemError, problem_responses
from app.run_store import new_id
from app.schemas import FitOut, FitRequest, FitStatus
from app.settings import Settings
from app.tables import FitRow, FitRunRow, RunRow, utcnow
from model.hitch import MODELS, get_model

router = APIRouter(prefix="/fits", tags=["fits"])

FitId = Annotated[str, Path(description="Fit id (from POST /fits).", max_length=64)]

REPORT_FILES = {
    "json": ("report.json", "application/json"),
    "md": ("report.md", "text/markdown; charset=utf-8"),
    "html": ("report.html", "text/html; charset=utf-8"),
    "csv": ("runs.csv", "text/csv; charset=utf-8"),
}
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


def get_fit_row(session, fit_id: str) -> FitRow:
    row = session.get(FitRow, fit_id)
    if row is None:
        raise ProblemError(404, f"no fit {fit_id}; POST /fits starts one", kind="not-found")
    return row


def _available_roles(channels_used: dict) -> set[str]:
    roles = set(channels_used or {})
    if "speed" in roles:
        # The run derives acceleration (when Ax is absent) and displacement from speed.
        roles |= {"accel", "displacement"}
    return roles


def _cap(status: int, detail: str, cap: str, limit: float, requested: float) -> ProblemError:
    return ProblemError(status, detail, kind="request-cap", title="Request over a cap", cap=cap,
                        limit=limit, requested=requested)


def check_run_count(run_ids: list[str], settings: Settings, what: str = "fit") -> None:
    """422 when a request names more runs than HITCHFIT_MAX_RUNS_PER_FIT (checked before the
    runs are looked up, so a huge list costs no query)."""
    if len(run_ids) > settings.max_runs_per_fit:
        raise _cap(422, f"{len(run_ids)} runs in one {what}, over the cap of "
                   f"{settings.max_runs_per_fit} (HITCHFIT_MAX_RUNS_PER_FIT); split the {what} "
                   "by load case", "HITCHFIT_MAX_RUNS_PER_FIT", settings.max_runs_per_fit,
                   len(run_ids))


def validate_fit_request(body: FitRequest, rows: dict[str, RunRow], settings: Settings) -> None:
    """Everything that can be checked before queueing (after :func:`check_run_count`): 422
    naming what to change."""
    missing = [i for i in body.run_ids if i not in rows]
    if missing:
        raise ProblemError(422, f"no run(s) {', '.join(missing)}; upload them first (POST /runs) "
                           "or pick ids from GET /runs", kind="unknown-run", run_ids=missing)
    runs = [rows[i] for i in body.run_ids]

    names: dict[str, str] = {}
    for r in runs:
        if r.name in names:
            raise ProblemError(422, f"runs {names[r.name]} and {r.id} are both named {r.name!r}; "
                               "a fit reports per run name: upload one of them with another "
                               "name (form field 'name')", kind="duplicate-run-name")
        names[r.name] = r.id

    if body.model not in MODELS:
        raise ProblemError(422, f"unknown model {body.model!r}; known: "
                           f"{', '.join(sorted(MODELS))} (GET /models)", kind="unknown-model")
    for name in body.compare or []:
        if name not in MODELS:
            raise ProblemError(422, f"unknown model {name!r} in compare; known: "
                               f"{', '.join(sorted(MODELS))}", kind="unknown-model")
    try:
        model = get_model(body.model, **body.model_options)
    except (TypeError, ValueError, KeyError) as exc:
        raise ProblemError(422, f"model_options {body.model_options!r} do not suit model "
                           f"{body.model!r}: {exc}", kind="model-options") from exc

    params = list(model.param_names)
    for field in ("bounds", "fixed"):
        unknown = [p for p in getattr(body, field) if p not in params]
        if unknown:
            raise ProblemError(422, f"{field} names unknown parameter(s) {', '.join(unknown)} of "
                               f"model {body.model!r}; its parameters: {', '.join(params)}",
                               kind="unknown-parameter")
    for p, (lo, hi) in body.bounds.items():
        if not lo < hi:
            raise ProblemError(422, f"bounds of {p} are [{lo}, {hi}]: the low bound must be "
                               "below the high one", kind="bounds")
    both = sorted(set(body.bounds) & set(body.fixed))
    if both:
        raise ProblemError(422, f"{', '.join(both)} both bounded and fixed; give each parameter "
                           "bounds or a fixed value, not both", kind="bounds")
    if len(body.fixed) >= len(params):
        raise ProblemError(422, "every parameter is fixed: leave at least one free to fit",
                           kind="bounds")
    unknown_w = [k for k in body.weights if k not in rows or k not in body.run_ids]
    if unknown_w:
        raise ProblemError(422, f"weights name run(s) {', '.join(unknown_w)} that are not in "
                           "run_ids; weights are keyed by run id", kind="weights")
    bad_w = [k for k, w in body.weights.items() if w < 0]
    if bad_w:
        raise ProblemError(422, f"negative weight for run(s) {', '.join(bad_w)}; weights must "
                           "be >= 0", kind="weights")
    if body.window and body.window.start_s is not None and body.window.stop_s is not None \
            and not body.window.start_s < body.window.stop_s:
        raise ProblemError(422, f"window start_s {body.window.start_s} is not before stop_s "
                           f"{body.window.stop_s}", kind="window")

    if not body.single_group:
        no_payload = [f"{r.name} ({r.id})" for r in runs if r.payload_kg is None]
        if no_payload:
            raise ProblemError(422, f"run(s) {', '.join(no_payload)} have no payload: upload "
                               "them again with form field payload_kg, name them thesis-style "
                               "(BR20080 = 20 t at 80 km/h), or set single_group to fit all "
                               "runs as one group", kind="no-payload")

    needed = {"hitch_fx", *model.required_roles()}
    for r in runs:
        lacking = sorted(needed - _available_roles(r.channels_used))
        if lacking:
            raise ProblemError(422, f"run {r.name} ({r.id}) has no channel for "
                               f"{', '.join(lacking)}, which model {body.model!r} needs; upload "
                               "it with channel_map naming the file's channel for each role "
                               "(e.g. {\"hitch_fx\": \"Fx_H2\"})", kind="missing-channel",
                               run_id=r.id, roles=lacking)

    defaults = fit_option_defaults()
    pso = {k: (v if v is not None else defaults[k])
           for k, v in body.pso.model_dump().items() if k in ("particles", "iterations",
                                                              "restarts")}
    for key, cap_name, cap in (("particles", "HITCHFIT_MAX_PARTICLES", settings.max_particles),
                               ("iterations", "HITCHFIT_MAX_ITERATIONS", settings.max_iterations),
                               ("restarts", "HITCHFIT_MAX_RESTARTS", settings.max_restarts)):
        if pso[key] > cap:
            raise _cap(422, f"pso.{key} = {pso[key]} is over the cap of {cap} ({cap_name}); ask "
                       f"for fewer {key}", cap_name, cap, pso[key])
    samples = sum(r.n_samples for r in runs)
    work = float(pso["particles"]) * pso["iterations"] * pso["restarts"] * samples
    if work > settings.max_fit_work:
        raise _cap(422, f"particles x iterations x restarts x samples = {pso['particles']} x "
                   f"{pso['iterations']} x {pso['restarts']} x {samples} = {work:.3g}, over the "
                   f"cap of {settings.max_fit_work:.3g} (HITCHFIT_MAX_FIT_WORK); use fewer "
                   "particles, iterations or restarts, or fewer or shorter runs",
                   "HITCHFIT_MAX_FIT_WORK", settings.max_fit_work, work)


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
    check_run_count(body.run_ids, settings)
    with services.factory() as session:
        if idempotency_key:
            existing = session.scalar(select(FitRow).where(FitRow.idempotency_key ==
                                                           idempotency_key))
            if existing is not None:
                return _replay(existing, digest, idempotency_key)
        rows = {r.id: r for r in session.scalars(select(RunRow).where(
            RunRow.id.in_(body.run_ids)))}
        validate_fit_request(body, rows, settings)
        now = utcnow()
        row = FitRow(id=new_id(), status="queued", request=request, run_ids=list(body.run_ids),
                     idempotency_key=idempotency_key or None, request_sha256=digest, progress=0.0,
                     cancel_requested=False, created_at=now, updated_at=now)
        session.add(row)
        session.flush()
        session.add_all([FitRunRow(fit_id=row.id, run_id=i) for i in body.run_ids])
        try:
            session.commit()
        except IntegrityError:
            session.rollback()
            existing = None
            if idempotency_key:
                existing = session.scalar(select(FitRow).where(
                    FitRow.idempotency_key == idempotency_key))
            if existing is None:
                raise ProblemError(409, "a run of this fit was deleted while the fit was being "
                                   "created; upload it again", kind="conflict") from None
            return _replay(existing, digest, idempotency_key)
    runner.wake()
    return _accepted(row)


def _replay(existing: FitRow, digest: str, key: str) -> JSONResponse:
    if existing.request_sha256 != digest:
        raise ProblemError(422, f"Idempotency-Key {key!r} was used for another request (fit "
                           f"{existing.id}); use a new key for a new request",
                           kind="idempotency-key-reused", fit_id=existing.id)
    return _accepted(existing)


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
    # The reports (tens of kB of JSON each) are neither loaded nor parsed for a listing.
    stmt = (select(FitRow).options(defer(FitRow.report))
            .order_by(FitRow.created_at.desc(), FitRow.id))
    if status is not None:
        stmt = stmt.where(FitRow.status == status)
    return [fit_out(row, with_report=False)
            for row in session.scalars(stmt.offset(offset).limit(limit))]


@router.get(
    "/{fit_id}",
    response_model=FitOut,
    summary="A fit: status, progress and, once succeeded, its report",
    responses=problem_responses(401, 404, 422),
)
def get_fit(fit_id: FitId, session: SessionDep) -> FitOut:
    return fit_out(get_fit_row(session, fit_id))


@router.delete(
    "/{fit_id}",
    response_model=FitOut,
    summary="Cancel a fit",
    responses={200: {"description": "Cancelled (it was queued, or already cancelled)."},
               202: {"model": FitOut, "description": "Cancellation requested: the running fit "
                     "stops within a PSO iteration; poll until `status` is `cancelled`."},
               **problem_responses(401, 404, 409, 422)},
)
def cancel_fit(fit_id: FitId, session: SessionDep) -> JSONResponse:
    row = get_fit_row(session, fit_id)
    now = utcnow()
    if row.status == "queued":
        done = session.execute(
            update(FitRow).where(FitRow.id == fit_id, FitRow.status == "queued")
            .values(status="cancelled", cancel_requested=True, cancel_reason="user",
                    finished_at=now, updated_at=now)
            .execution_options(synchronize_session=False)).rowcount
        session.commit()
        if done:
            session.refresh(row)
            return JSONResponse(fit_out(row).model_dump(mode="json"), status_code=200)
        session.refresh(row)  # it started meanwhile: cancel it running
    if row.status == "running":
        session.execute(update(FitRow).where(FitRow.id == fit_id, FitRow.status == "running")
                        .values(cancel_requested=True, cancel_reason="user", updated_at=now)
                        .execution_options(synchronize_session=False))
        session.commit()
        session.refresh(row)
        return JSONResponse(fit_out(row).model_dump(mode="json"), status_code=202)
    if row.status == "cancelled":
        return JSONResponse(fit_out(row).model_dump(mode="json"), status_code=200)
    raise ProblemError(409, f"fit {fit_id} already {row.status}; only a queued or running fit "
                       "can be cancelled", kind="conflict", fit_status=row.status)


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


def _artifact_path(settings: Settings, row: FitRow, relative: str):
    if relative not in set(row.artifacts or []):
        return None
    path = settings.fits_dir / row.id / relative
    return path if path.is_file() else None


@router.get(
    "/{fit_id}/report",
    summary="A fit's report as JSON, Markdown, HTML or CSV",
    response_class=Response,
    responses={200: {"description": "report.json, report.md, report.html (its plots link to "
                                    "/fits/{id}/plots/...) or runs.csv (the per-run table).",
                     "content": {
                         "application/json": {"schema": {"type": "object"}, "example": {
                             "model": "velocity", "load_cases": [{
                                 "payload_kg": 20000.0, "runs": ["BR20060", "BR20080", "BR20100"],
                                 "parameters": {"A21": 180.0, "A22": 22000.0, "A23": 2.5,
                                                "B24": 0.08, "C25": 2500.0, "O_ff": 400.0},
                                 "cost_rms_N": 1530.2, "n_samples": 1443}]}},
                         "text/markdown": {"schema": {"type": "string"},
                                           "example": "# hitchfit report: velocity\n..."},
                         "text/html": {"schema": {"type": "string"},
                                       "example": "<!DOCTYPE html>\n<html lang=\"en\">..."},
                         "text/csv": {"schema": {"type": "string"}, "example":
                                      "payload_kg,run,speed_kmh,model,rms_model_N,...\n"
                                      "20000.0,BR20080,80.0,velocity,41234.5,...\n"}}},
               **problem_responses(401, 404, 409, 422)},
)
def get_report(
    fit_id: FitId,
    session: SessionDep,
    settings: SettingsDep,
    fmt: Annotated[Literal["json", "md", "html", "csv"], Query(alias="format")] = "json",
) -> Response:
    row = get_fit_row(session, fit_id)
    _require_succeeded(row)
    fname, media = REPORT_FILES[fmt]
    path = _artifact_path(settings, row, fname)
    if path is None:
        if fmt == "json" and row.report is not None:
            return JSONResponse(row.report)
        raise ProblemError(404, f"fit {fit_id} has no {fname} (its report files are gone from "
                           "the data directory); fit again", kind="not-found")
    return FileResponse(path, media_type=media)


@router.get(
    "/{fit_id}/plots/{name}",
    summary="A plot of a fit's report (PNG or SVG)",
    response_class=Response,
    responses={200: {"description": "The plot.", "content": {"image/png": {}, "image/svg+xml": {}}},
               **problem_responses(401, 404, 409, 422)},
)
def get_plot(
    fit_id: FitId,
    session: SessionDep,
    settings: SettingsDep,
    name: Annotated[str, Path(description="File name from the fit's `links.plots`, e.g. "
                              "`fit_20000kg.png`; `.svg` for the vector version.",
                              max_length=200, examples=["fit_20000kg.png"])],
) -> Response:
    row = get_fit_row(session, fit_id)
    _require_succeeded(row)
    path = _artifact_path(settings, row, f"plots/{name}") if _PLOT_NAME.match(name) else None
    if path is None:
        have = [n.removeprefix("plots/") for n in row.artifacts or [] if n.startswith("plots/")]
        raise ProblemError(404, f"fit {fit_id} has no plot {name!r}; it has: "
                           f"{', '.join(sorted(have)) or 'none'}", kind="not-found")
    media = "image/svg+xml" if name.endswith(".svg") else "image/png"
    return FileResponse(path, media_type=media)

