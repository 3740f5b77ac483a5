"""``/runs``: upload TruckSim runs, list them, read their channels in SI units, delete them."""

from __future__ import annotations

import io
import json
import math
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, File, Form, Path, Query, Request, Response, UploadFile
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from sqlalchemy import select

from app import fit_store
from app.dependencies import PageLimit, PageOffset, ServicesDep, SessionDep
from app.errors import Conflict
from app.problems import RUN_BYTES_LOST_EXAMPLE, ProblemError, problem_responses
from app.run_store import (
    CANONICAL_COLUMNS,
    clean_file_name,
    delete_run,
    delete_run_blobs,
    get_row,
    rebuild_run,
    run_columns,
    store_upload,
    store_zip,
)
from app.schemas import RunOut, SkippedMember, ZipRunOut, ZipUploadOut
from app.security_headers import content_disposition
from app.tables import RunRow
from model import csvsafe
from model.formats.zipped import is_zip
from model.jsonsafe import json_safe

router = APIRouter(prefix="/runs", tags=["runs"])

RunId = Annotated[str, Path(description="Run id (from POST /runs or GET /runs).", max_length=64)]


def run_out(row: RunRow) -> RunOut:
    s = row.summary or {}
    return RunOut(
        id=row.id,
        sha256=row.sha256,
        name=row.name,
        format=row.format,
        n_samples=row.n_samples,
        duration_s=s.get("duration_s"),
        sample_interval_s=s.get("sample_interval_s"),
        channels=s.get("channels") or [],
        payload_kg=row.payload_kg,
        speed_kmh=row.speed_kmh,
        brake_onset_s=s.get("brake_onset_s"),
        peak_decel_g=s.get("peak_decel_g"),
        hitch_fx_min_N=s.get("hitch_fx_min_N"),
        hitch_fz_static_N=s.get("hitch_fz_static_N"),
        files=[{"name": f.name, "sha256": f.sha256, "size_bytes": f.size_bytes} for f in row.files],
        channel_map=dict(row.channels_used or {}),
        warnings=list(row.warnings or []),
        created_at=row.created_at,
    )


def require_multipart(request: Request) -> None:
    content_type = request.headers.get("content-type", "")
    if not content_type.lower().startswith("multipart/form-data"):
        got = content_type.split(";")[0] or "no content type"
        raise ProblemError(
            415, f"send the run files as multipart/form-data (field 'files'), not {got}: e.g. "
            "curl -F files=@BR10060.csv http://127.0.0.1:8000/runs", kind="unsupported-media-type")


def _channel_map(text: str | None) -> dict[str, str] | None:
    if text is None or not text.strip():
        return None
    example = '{"brake": "PbkCh_L1", "hitch_fx": "Fx_H2"}'
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ProblemError(422, f"channel_map is not valid JSON ({exc.msg} at character "
                           f"{exc.pos}); send a JSON object role -> channel, e.g. {example}",
                           kind="channel-map") from exc
    if not isinstance(value, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in value.items()):
        raise ProblemError(422, f"channel_map must be a JSON object of role -> channel name "
                           f"strings, e.g. {example}", kind="channel-map")
    return value


_UPLOAD_DOC = """Upload one run: one CSV, MAT or MDF4 (`.mf4`) file, or an `.erd` + `.bin` pair, or a
`.vs` + `.vsb` pair, as multipart field `files` (repeat it for a pair). The format is detected
from the content; file names only pair the files and appear in messages.

Or upload many runs at once: one `.zip` of run files (a TruckSim/CarSim `Results` folder with
its `Run_<uuid>` folders, or any tree of runs) as the only file. Every run in it is stored and
the answer is `{"runs": [...], "skipped": [{"member", "reason"}]}` (201 if any run is new, 200
if all were stored before): each run is named from its title, else its folder; payload and speed
from the form fields (for every run), else a `manifest.json` in the zip, else a thesis-style
name. Members that are not runs (`.par` files, pictures, a zip inside the zip) or cannot be read
are listed in `skipped` with the reason. A zip with an absolute, `..` or link member is a 422;
one over a limit (uncompressed size `HITCHFIT_MAX_UNZIPPED_MB`, 5000 members, a compression
ratio of 100) is a 413 naming the limit; nothing is stored then.

Payload and initial speed come from the form fields if given, else from a thesis-style name
(`BR20080` = 20 000 kg at 80 km/h) in the file name or title. `channel_map` renames roles to the
file's channels, e.g. `{"brake": "PbkCh_L1"}`.

Answers 201 with the new run, or 200 with the existing run when the same bytes were uploaded
before with the same fields. A file that cannot be used is a 422 naming the file and the line,
record or channel; nothing is stored then.

    curl -F files=@BR20080.csv http://127.0.0.1:8000/runs
    curl -F files=@run.erd -F files=@run.bin -F payload_kg=20000 http://127.0.0.1:8000/runs
    curl -F files=@Results.zip -F payload_kg=20000 http://127.0.0.1:8000/runs
"""


_RUN_EXAMPLE = RunOut.model_config["json_schema_extra"]["examples"][0]
_UPLOAD_EXAMPLES = {
    "run": {"summary": "One run", "value": _RUN_EXAMPLE},
    "zip": {"summary": "A zip of runs", "value": {
        "runs": [{**_RUN_EXAMPLE, "name": "BR20080 hitchfit reference: 20000 kg cargo, 80 km/h",
                  "member": "Results/Run_3f2a9c1e-6b7d-4e1a-9c2f-0a1b2c3d4e5f/LastRun.erd",
                  "created": True}],
        "skipped": [{"member": "Results/Run_3f2a9c1e-6b7d-4e1a-9c2f-0a1b2c3d4e5f/LastRun.par",
                     "reason": "not a run: unknown format: text whose first line is 'PARSFILE'"}],
    }},
}


@router.post(
    "",
    status_code=201,
    response_model=RunOut | ZipUploadOut,
    summary="Upload a run (or a zip of runs)",
    description=_UPLOAD_DOC,
    dependencies=[Depends(require_multipart)],
    openapi_extra={"requestBody": {"content": {"multipart/form-data": {"example": {
        "files": ["(the bytes of BR20080.erd)", "(the bytes of BR20080.bin)"],
        "payload_kg": 20000, "speed_kmh": 80, "channel_map": '{"brake": "PbkCh_L1"}'}}}}},
    responses={
        200: {"model": RunOut, "description": "The same upload was stored before: that run."},
        201: {"description": "Stored; `Location` is the new run. A zip: every run in it, and "
                             "the members skipped.",
              "headers": {"Location": {"description": "/runs/{id} (not for a zip)",
                                       "schema": {"type": "string"}}},
              "content": {"application/json": {"examples": _UPLOAD_EXAMPLES}}},
        **problem_responses(400, 401, 413, 415, 422, 507),
    },
)
async def upload_run(
    response: Response,
    services: ServicesDep,
    files: Annotated[list[UploadFile], File(
        description="The run's file(s): one .csv/.mat/.mf4, or .erd + .bin, or .vs + .vsb; or "
        "one .zip of runs.")],
    payload_kg: Annotated[float | None, Form(ge=0, le=1e6, description="Cargo mass (kg).",
                                             examples=[20000])] = None,
    speed_kmh: Annotated[float | None, Form(gt=0, le=1000, description="Initial speed (km/h).",
                                            examples=[80])] = None,
    name: Annotated[str | None, Form(max_length=255, description="Run name (default: the file "
                                     "name's stem; not with a zip).", examples=["BR20080"])] = None,
    channel_map: Annotated[str | None, Form(
        max_length=10_000, description='JSON object role -> channel, e.g. {"brake": "PbkCh_L1"}; '
        'roles: speed, accel, hitch_fx, hitch_fz, brake, station, trailer_speed, trailer_accel.',
        examples=['{"brake": "PbkCh_L1"}'])] = None,
) -> RunOut:
    cmap = _channel_map(channel_map)
    uploads = []
    for f in files:
        uploads.append((f.filename or "", await f.read()))
    if len(uploads) == 1 and is_zip(uploads[0][1]):
        source = clean_file_name(uploads[0][0], 0)
        got = await run_in_threadpool(
            store_zip, services.factory, services.blobs, uploads[0][1], source=source,
            max_unzipped_bytes=services.settings.max_unzipped_bytes, name=name or None,
            payload_kg=payload_kg, speed_kmh=speed_kmh, channel_map=cmap)
        response.status_code = 201 if any(s.created for _, s in got.runs) else 200
        return ZipUploadOut(
            runs=[ZipRunOut(**run_out(s.row).model_dump(), member=member, created=s.created)
                  for member, s in got.runs],
            skipped=[SkippedMember(**item) for item in got.skipped])
    stored = await run_in_threadpool(
        store_upload, services.factory, services.blobs, uploads, name=name or None,
        payload_kg=payload_kg, speed_kmh=speed_kmh, channel_map=cmap)
    response.status_code = 201 if stored.created else 200
    response.headers["Location"] = f"/runs/{stored.row.id}"
    return run_out(stored.row)


@router.get(
    "",
    response_model=list[RunOut],
    summary="List runs",
    responses=problem_responses(401, 422),
)
def list_runs(
    session: SessionDep,
    payload_kg: Annotated[float | None, Query(ge=0, le=1e6, description="Only runs of this "
                                              "payload (kg).", examples=[20000])] = None,
    limit: PageLimit = 100,
    offset: PageOffset = 0,
) -> list[RunOut]:
    """Runs in upload order, optionally those of one load case."""
    stmt = select(RunRow).order_by(RunRow.created_at, RunRow.id)
    if payload_kg is not None:
        stmt = stmt.where(RunRow.payload_kg.between(payload_kg - 0.5, payload_kg + 0.5))
    rows = session.scalars(stmt.offset(offset).limit(limit)).all()
    return [run_out(r) for r in rows]


@router.get(
    "/{run_id}",
    response_model=RunOut,
    summary="One run",
    responses=problem_responses(401, 404, 422),
)
def get_run(run_id: RunId, session: SessionDep) -> RunOut:
    return run_out(get_row(session, run_id))


def _fmt(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else ""


@router.get(
    "/{run_id}/data",
    summary="A run's channels in SI units",
    response_class=Response,
    responses={
        200: {"description": "The channels, as JSON (`columns`, `units`, `data`) or CSV (header "
                             "row, then one row per sample).",
              "content": {
                  "application/json": {"schema": {"type": "object"}, "example": {
                      "run_id": "4f1c0b2a9d7e4e35a1f6c3b8d2e0a9f1", "name": "BR20080",
                      "n_samples": 3, "columns": ["time_s", "hitch_fx_N"],
                      "units": {"time_s": "s", "hitch_fx_N": "N"},
                      "data": {"time_s": [0.0, 0.025, 0.05],
                               "hitch_fx_N": [-512.0, -515.2, -519.8]}}},
                  "text/csv": {"schema": {"type": "string"},
                               "example": "time_s,hitch_fx_N\n0.0,-512.0\n0.025,-515.2\n"}}},
        **problem_responses(401, 404, 409, 422, examples=RUN_BYTES_LOST_EXAMPLE),
    },
)
def get_run_data(
    run_id: RunId,
    services: ServicesDep,
    session: SessionDep,
    channels: Annotated[list[str] | None, Query(
        description="Channels to return (repeat or comma-separate). Canonical SI channels: "
        + ", ".join(CANONICAL_COLUMNS) + "; any other name is a channel of the file, converted "
        "to SI where the file states its unit. Default: all canonical channels the run has.",
        max_length=2000, examples=[["hitch_fx_N,speed_mps"]])] = None,
    fmt: Annotated[Literal["json", "csv"], Query(alias="format")] = "json",
) -> Response:
    row = get_row(session, run_id)
    run = rebuild_run(row, services.blobs)
    names = [n.strip() for item in (channels or []) for n in item.split(",") if n.strip()]
    if names and "time_s" not in names:
        names = ["time_s", *names]
    cols = run_columns(run, names or None)
    if fmt == "csv":
        buf = io.StringIO()
        writer = csvsafe.writer(buf)  # channel names are the file's, and may look like formulas
        writer.writerow([c for c, _, _ in cols])
        for i in range(run.n_samples):
            writer.writerow([_fmt(v[i]) for _, _, v in cols])
        return Response(buf.getvalue(), media_type="text/csv; charset=utf-8",
                        headers={"Content-Disposition": content_disposition(f"{row.id}.csv")})
    body = {
        "run_id": row.id,
        "name": row.name,
        "n_samples": run.n_samples,
        "columns": [c for c, _, _ in cols],
        "units": {c: u for c, u, _ in cols},
        "data": {c: json_safe(v) for c, _, v in cols},
    }
    return JSONResponse(body)


@router.delete(
    "/{run_id}",
    status_code=204,
    summary="Delete a run",
    response_class=Response,
    responses={204: {"description": "Deleted, with its bytes unless another run shares them."},
               **problem_responses(401, 404, 409, 422)},
)
def remove_run(run_id: RunId, services: ServicesDep, session: SessionDep) -> Response:
    """Refused (409) while a queued or running fit uses the run; finished fits keep their
    reports."""
    row = get_row(session, run_id)
    active = fit_store.active_fits_of_run(session, run_id)
    if active:
        listed = ", ".join(f"{fid} ({status})" for fid, status in active)
        raise Conflict(f"run {run_id} is used by fit(s) {listed}; cancel them (DELETE "
                       "/fits/{id}) or wait for them to finish, then delete the run",
                       fits=[fid for fid, _ in active])
    digests = delete_run(session, row)
    session.commit()
    delete_run_blobs(services.factory, services.blobs, digests)
    return Response(status_code=204)
