"""``/analysis``: the load-transfer analysis of a set of runs, answered directly, plots kept.

The analysis is cheap (no optimisation), so it runs in the request (in a worker thread, off the
event loop) rather than as a job. Its files are kept under ``<data_dir>/analyses/<id>`` where the
id is derived from the run ids, so the same request is answered from disk the second time and its
plots stay addressable at ``/analysis/{id}/plots/{name}``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
from pathlib import Path as FsPath
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Path, Query, Response
from fastapi.responses import FileResponse, JSONResponse

from app import scratch
from app.dependencies import ServicesDep, SessionDep, SettingsDep, require_json
from app.fit_request import check_run_count
from app.openapi import BINARY
from app.problems import (
    JSON_BODY_EXAMPLES,
    RUN_BYTES_LOST_EXAMPLE,
    ProblemError,
    problem_responses,
    run_format_problem,
)
from app.run_store import get_rows, rebuild_run
from app.schemas import AnalysisOut, AnalysisRequest
from app.settings import Settings
from model.errors import RunFormatError

router = APIRouter(prefix="/analysis", tags=["analysis"])
log = logging.getLogger("hitchfit.app")

_ID = re.compile(r"^[0-9a-f]{32}$")
_PLOT_NAME = re.compile(r"^[A-Za-z0-9_.-]{1,200}\.(png|svg)$")

AnalysisId = Annotated[str, Path(description="From POST /analysis.", max_length=64)]


def analysis_id(run_ids: list[str]) -> str:
    return hashlib.sha256("\n".join(run_ids).encode()).hexdigest()[:32]


def _dir(settings: Settings, aid: str) -> FsPath:
    return settings.analyses_dir / aid


def _compute(services, session, run_ids: list[str], out: FsPath) -> None:
    from optim.analysis import analyze_runs
    from optim.analysis_report import write_analysis

    # (half-written analyses a crash left are removed at start-up: app.startup)
    runs = [rebuild_run(row, services.blobs) for row in get_rows(session, run_ids)]
    partial = out.with_name(f"{out.name}.partial-{scratch.tag()}-{id(runs)}")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        analysis = analyze_runs(runs)
        write_analysis(analysis, partial, plots=True)
    except RunFormatError as exc:
        shutil.rmtree(partial, ignore_errors=True)
        raise run_format_problem(exc) from exc
    except ValueError as exc:
        shutil.rmtree(partial, ignore_errors=True)
        raise ProblemError(422, f"the runs cannot be analysed: {exc}", kind="analysis") from exc
    (partial / "run_ids.json").write_text(json.dumps(run_ids))
    try:
        os.replace(partial, out)
    except OSError:
        # The same analysis finished in parallel; theirs is as good as ours.
        shutil.rmtree(partial, ignore_errors=True)


def _plots(aid: str, out: FsPath) -> list[str]:
    d = out / "plots"
    if not d.is_dir():
        return []
    return [f"/analysis/{aid}/plots/{p.name}" for p in sorted(d.iterdir())
            if _PLOT_NAME.match(p.name)]


class _Unreadable(Exception):
    """An analysis directory whose files are gone or damaged (it is derived data)."""


def _answer(aid: str, out: FsPath, fmt: str) -> Response:
    try:
        if fmt == "md":
            text = (out / "analysis.md").read_text(encoding="utf-8")
            # Plot links in the file are relative to its directory; make them the API's URLs.
            text = text.replace("](plots/", f"](/analysis/{aid}/plots/")
            return Response(text, media_type="text/markdown; charset=utf-8")
        run_ids = json.loads((out / "run_ids.json").read_text())
        analysis = json.loads((out / "analysis.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise _Unreadable(str(exc)) from exc
    body = AnalysisOut(id=aid, run_ids=run_ids, analysis=analysis, plots=_plots(aid, out))
    return JSONResponse(body.model_dump(mode="json"))


def _served(aid: str, out: FsPath, fmt: str) -> Response:
    try:
        return _answer(aid, out, fmt)
    except _Unreadable as exc:
        log.error("analysis %s cannot be read back: %s", aid, exc)
        raise ProblemError(404, f"analysis {aid}'s files are missing from or damaged in the "
                           "server's data directory; POST /analysis with its run_ids computes it "
                           "again", kind="not-found") from exc


_FORMAT = Annotated[Literal["json", "md"], Query(alias="format", description="json (the "
                                                 "analysis object) or md (Markdown summary).")]
_OK = {200: {"description": "The analysis (JSON), or its Markdown summary with ?format=md.",
             "content": {"text/markdown": {"schema": {"type": "string"}, "example":
                                           "# Load-transfer analysis\n\n## Per run\n\n| run | "
                                           "payload (t) | speed (km/h) | ...\n"}}}}


@router.post(
    "",
    summary="Load-transfer analysis of runs",
    dependencies=[Depends(require_json)],
    response_model=AnalysisOut,
    responses={**_OK, **problem_responses(400, 401, 409, 413, 415, 422,
                                          examples={**JSON_BODY_EXAMPLES,
                                                    **RUN_BYTES_LOST_EXAMPLE})},
)
def create_analysis(body: AnalysisRequest, services: ServicesDep, session: SessionDep,
                    settings: SettingsDep, fmt: _FORMAT = "json") -> Response:
    """Per run: the semitrailer's longitudinal load transfer (thesis Eq. 1), F_zh and the trailer
    axle load, their peaks and the peak |F_xh|; across runs, the peaks against initial speed per
    payload with a fitted linear trend. Plots are addressable at the URLs in `plots`."""
    run_ids = list(dict.fromkeys(body.run_ids))
    check_run_count(run_ids, settings, "analysis")
    aid = analysis_id(run_ids)
    out = _dir(settings, aid)
    if (out / "analysis.json").is_file():
        try:
            return _answer(aid, out, fmt)
        except _Unreadable:
            shutil.rmtree(out, ignore_errors=True)  # derived data: compute it again
    _compute(services, session, run_ids, out)
    return _served(aid, out, fmt)


def _existing(settings: Settings, aid: str) -> FsPath:
    out = _dir(settings, aid) if _ID.match(aid) else None
    if out is None or not (out / "analysis.json").is_file():
        raise ProblemError(404, f"no analysis {aid}; POST /analysis computes one",
                           kind="not-found")
    return out


@router.get(
    "/{analysis_id}",
    summary="An analysis computed before",
    response_model=AnalysisOut,
    responses={**_OK, **problem_responses(401, 404, 422)},
)
def get_analysis(analysis_id: AnalysisId, settings: SettingsDep, fmt: _FORMAT = "json") -> Response:
    return _served(analysis_id, _existing(settings, analysis_id), fmt)


@router.get(
    "/{analysis_id}/plots/{name}",
    summary="A plot of an analysis (PNG or SVG)",
    response_class=Response,
    responses={200: {"description": "The plot.", "content": {"image/png": {"schema": BINARY},
                                                            "image/svg+xml": {"schema": BINARY}}},
               **problem_responses(401, 404, 422)},
)
def get_analysis_plot(analysis_id: AnalysisId, settings: SettingsDep,
                      name: Annotated[str, Path(max_length=200, description="File name from "
                                                "the analysis's `plots`.",
                                                examples=["peaks_vs_speed.png"])]) -> Response:
    out = _existing(settings, analysis_id)
    path = out / "plots" / name
    if not _PLOT_NAME.match(name) or not path.is_file():
        have = [u.rsplit("/", 1)[-1] for u in _plots(analysis_id, out)]
        raise ProblemError(404, f"analysis {analysis_id} has no plot {name!r}; it has: "
                           f"{', '.join(have) or 'none'}", kind="not-found")
    return FileResponse(path, media_type="image/svg+xml" if name.endswith(".svg") else "image/png")
