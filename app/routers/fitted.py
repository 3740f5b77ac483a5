"""``/fits/{id}/predictions`` and ``/fits/{id}/export``: a finished fit's model in use.

Predictions run in the request (a few runs through a fitted model, no optimisation): the runs are
read back from their stored bytes (:func:`app.run_store.rebuild_run`) and predicted by
:class:`optim.predict.FittedModel` from the fit's stored report. Exports are
:mod:`optim.export` of the same report.
"""

from __future__ import annotations

import csv
import io
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from app import fit_request, fit_store
from app.dependencies import ServicesDep, SessionDep, SettingsDep, require_json
from app.problems import RUN_BYTES_LOST_EXAMPLE, ProblemError, problem_responses
from app.routers.fits import FitId, _require_succeeded
from app.run_store import get_rows, rebuild_run
from app.tables import FitRow

router = APIRouter(prefix="/fits", tags=["fits"])


class PredictionRequest(BaseModel):
    """Runs (already uploaded) to predict with the fit's model."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"run_ids": ["4f1c0b2a9d7e4e35a1f6c3b8d2e0a9f1"]}]})

    run_ids: list[Annotated[str, Field(max_length=64)]] = Field(
        ..., min_length=1, description="Ids of uploaded runs (POST /runs).",
        examples=[["4f1c0b2a9d7e4e35a1f6c3b8d2e0a9f1"]])


def _fitted(row: FitRow):
    from optim.predict import FittedModel, ReportError

    _require_succeeded(row)
    try:
        return FittedModel.from_report(row.report or {})
    except ReportError as exc:
        raise ProblemError(409, f"fit {row.id}'s report cannot be used: {exc}",
                           kind="report-unusable") from exc


_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def _text_cell(text: str) -> str:
    # A spreadsheet would run a cell starting with these as a formula.
    return "'" + text if text.startswith(_FORMULA_START) else text


def _num(x) -> str:
    return "" if x is None else repr(float(x))


_PREDICTIONS_DOC = """Predict F_xh with the fit's model on uploaded runs, fitted or new.

Each run gets the coefficients of the load case of its payload, and the report's per-run scores
(`rms_model_N`, `rms_reference_N`, `rms_error_pct`, `rmse_N`, `nrmse_pct`, `r2`,
`max_abs_error_N`) over the fit's window; `metrics` is null for a run without a measured F_xh.
For the runs the fit was fitted on the scores equal the report's. The series cover the whole run:
`?format=json` (default) has them under `series` (`time_s`, `measured_N`, `predicted_N`,
`residual_N`), `?format=csv` answers them as one table of all runs.

A run whose payload is not a fitted load case is a 422 listing the fitted payloads
(`fitted_payloads_kg`); a run missing a channel the model needs is a 422 naming it (`roles`).
"""


@router.post(
    "/{fit_id}/predictions",
    dependencies=[Depends(require_json)],
    summary="Predict runs with a fit's model",
    description=_PREDICTIONS_DOC,
    response_class=Response,
    responses={200: {"description": "Per run: the load case used, the scores and the series.",
                     "content": {
                         "application/json": {"schema": {"type": "object"}, "example": {
                             "model": "velocity", "fitted_payloads_kg": [10000.0, 20000.0],
                             "window_s": None, "predictions": [{
                                 "run_id": "4f1c0b2a9d7e4e35a1f6c3b8d2e0a9f1", "name": "BR20080",
                                 "load_case_payload_kg": 20000.0, "fitted": False,
                                 "metrics": {"nrmse_pct": 7.2, "r2": 0.992},
                                 "series": {"time_s": [0.0, 0.025],
                                            "measured_N": [1033.9, 1033.9],
                                            "predicted_N": [1007.4, 1012.9],
                                            "residual_N": [-26.5, -21.0]}}]}},
                         "text/csv": {"schema": {"type": "string"}, "example":
                                      "run_id,run,time_s,measured_N,predicted_N,residual_N\n"
                                      "4f1c...,BR20080,0.0,1033.9,1007.4,-26.5\n"}}},
               **problem_responses(401, 404, 409, 413, 415, 422, examples={
                   **RUN_BYTES_LOST_EXAMPLE,
                   422: {"type": "urn:hitchfit:problem:payload-not-fitted",
                         "detail": "run 'BR25080' has a payload of 25000 kg, which is not a load "
                                   "case of this fit (fitted payloads: 10000 kg, 20000 kg, "
                                   "30000 kg) and the fit has no across-payload model; ...",
                         "fitted_payloads_kg": [10000.0, 20000.0, 30000.0]}})},
)
def predict_runs(
    fit_id: FitId,
    body: PredictionRequest,
    services: ServicesDep,
    session: SessionDep,
    settings: SettingsDep,
    fmt: Annotated[Literal["json", "csv"], Query(alias="format")] = "json",
) -> Response:
    from optim.predict import PredictionError, predictions_document

    fit_request.check_run_count(body.run_ids, settings, what="prediction")
    fitted = _fitted(fit_store.get(session, fit_id))
    rows = get_rows(session, body.run_ids)
    runs = [rebuild_run(row, services.blobs) for row in rows]
    try:
        predictions = fitted.predict(runs)
    except PredictionError as exc:
        run_id = next((row.id for row, run in zip(rows, runs, strict=True)
                       if run.name == exc.details.get("run")), None)
        extensions = {k: v for k, v in exc.details.items() if k not in ("source", "run")}
        raise ProblemError(422, f"run {run_id}: {exc}" if run_id else str(exc), kind=exc.kind,
                           field="run_ids", run_id=run_id, **extensions) from exc
    if fmt == "csv":
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(["run_id", "run", "time_s", "measured_N", "predicted_N", "residual_N"])
        for row, p in zip(rows, predictions, strict=True):
            name = _text_cell(p.name)
            for values in p.series_rows():
                w.writerow([row.id, name, *(_num(v) for v in values)])
        return Response(buf.getvalue(), media_type="text/csv; charset=utf-8",
                        headers={"Content-Disposition":
                                 f'inline; filename="predictions-{fit_id}.csv"'})
    return JSONResponse(predictions_document(fitted, predictions,
                                             run_ids=[row.id for row in rows]))


_EXPORT_DOC = """The fit's model for use outside hitchfit.

- `json`: the model, its equation, parameter names, units, values and standard errors per load
  case, the input units and sign conventions (and a lag's discrete filter per load case);
- `matlab`: a function file `hitchfit_<model>.m` defining `Fxh = hitchfit_<model>(v, a, x, Fzh,
  Sbr, m2)` with the coefficients as constants; `m2` (semitrailer mass, kg) selects the load case
  whose semitrailer mass is nearest. A 422 for a model computing F_zh from the load transfer;
- `csv`: one row per load case, one column per parameter and its standard error.

`dt_s` gives the sample interval of a lag's filter for fits whose report does not record it.
"""


@router.get(
    "/{fit_id}/export",
    summary="Export a fit's model (JSON, MATLAB function file, CSV)",
    description=_EXPORT_DOC,
    response_class=Response,
    responses={200: {"description": "The export.", "content": {
                         "application/json": {"schema": {"type": "object"}, "example": {
                             "format": "hitchfit-model", "model": "velocity",
                             "equation": "F_xh = -A21 v - A22 a + A23 x - B24 F_zh - C25 S_br "
                                         "- O_ff",
                             "load_cases": [{"payload_kg": 20000.0, "semitrailer_mass_kg": 28730.0,
                                             "values": {"A21": 180.0, "A22": 22000.0},
                                             "std_errors": {"A21": 12.0, "A22": 800.0}}]}},
                         "text/x-matlab": {"schema": {"type": "string"}, "example":
                                           "function Fxh = hitchfit_velocity(v, a, x, Fzh, Sbr, "
                                           "m2)\n..."},
                         "text/csv": {"schema": {"type": "string"}, "example":
                                      "model,payload_kg,semitrailer_mass_kg,A21,A21_std_error,"
                                      "...\n"}}},
               **problem_responses(401, 404, 409, 422)},
)
def export_model(
    fit_id: FitId,
    session: SessionDep,
    fmt: Annotated[Literal["json", "matlab", "csv"], Query(alias="format")] = "json",
    dt_s: Annotated[float | None, Query(gt=0, le=3600, description="Sample interval (s) of a "
                                        "lag's filter, for reports that do not record it.")] = None,
) -> Response:
    from optim.export import EXPORT_FORMATS, ExportError, export, export_json, function_name

    row = fit_store.get(session, fit_id)
    fitted = _fitted(row)
    try:
        if fmt == "json":
            return JSONResponse(export_json(row.report, dt_s=dt_s))
        text = export(row.report, fmt, dt_s=dt_s)
    except ExportError as exc:
        raise ProblemError(422, f"fit {fit_id} cannot be exported as {fmt}: {exc}",
                           kind="export", format=fmt) from exc
    media, suffix = EXPORT_FORMATS[fmt]
    stem = function_name(fitted.model.name) if fmt == "matlab" else f"model-{fit_id}"
    return Response(text, media_type=media,
                    headers={"Content-Disposition": f'attachment; filename="{stem}{suffix}"'})
