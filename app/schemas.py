"""Request and response bodies of the REST API (pydantic), with the examples the docs show."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from optim.options import DEFAULT_MODEL, LOOP_MODES
from optim.report_schema import report_model

__all__ = [
    "AnalysisOut",
    "AnalysisRequest",
    "ChannelInfo",
    "FitLinks",
    "FitOut",
    "FitReport",
    "FitRequest",
    "FitStatus",
    "Health",
    "ModelInfo",
    "ModelParameter",
    "PSOSettings",
    "RunFile",
    "RunOut",
    "SkippedMember",
    "Window",
    "ZipRunOut",
    "ZipUploadOut",
]

FitReport = report_model()
"""The report (``report.json``) as a pydantic model, made from the engine's dataclasses."""

FitStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]

RUN_ID_EXAMPLE = "4f1c0b2a9d7e4e35a1f6c3b8d2e0a9f1"
FIT_ID_EXAMPLE = "9a2b7c1d3e4f45a6b7c8d9e0f1a2b3c4"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# -- runs ------------------------------------------------------------------------------------

class ChannelInfo(BaseModel):
    name: str
    units: str | None = Field(None, description="As the file states them; null for CSV, which "
                              "carries none (VehicleSim's defaults apply).")


class RunFile(BaseModel):
    name: str = Field(..., description="The uploaded file name (metadata only).")
    sha256: str
    size_bytes: int


class RunOut(BaseModel):
    """A stored run: its id, the sha256 of its bytes and the fields of `hitchfit inspect --json`."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": RUN_ID_EXAMPLE,
        "sha256": "3a7bd3e2360a3d29eea436fcfb7e44c735d117c42d1c1835420b6b9942dd4f1b",
        "name": "BR20080", "format": "csv-native", "n_samples": 481, "duration_s": 12.0,
        "sample_interval_s": 0.025,
        "channels": [{"name": "Vx", "units": None}, {"name": "Fx_H", "units": None}],
        "payload_kg": 20000.0, "speed_kmh": 80.0, "brake_onset_s": 1.0, "peak_decel_g": 0.55,
        "hitch_fx_min_N": -98000.0, "hitch_fz_static_N": 147100.0,
        "files": [{"name": "BR20080.csv", "sha256": "3a7b...", "size_bytes": 81234}],
        "channel_map": {"speed": "Vx", "hitch_fx": "Fx_H"}, "warnings": [],
        "created_at": "2026-01-01T12:00:00Z",
    }]})

    id: str
    sha256: str = Field(..., description="sha256 of the primary file's bytes followed by the "
                        "sibling's (.bin/.vsb).")
    name: str
    format: str
    n_samples: int
    duration_s: float | None
    sample_interval_s: float | None
    channels: list[ChannelInfo]
    payload_kg: float | None
    speed_kmh: float | None
    brake_onset_s: float | None
    peak_decel_g: float | None
    hitch_fx_min_N: float | None
    hitch_fz_static_N: float | None
    files: list[RunFile]
    channel_map: dict[str, str] = Field(..., description="Role -> channel actually used.")
    warnings: list[str]
    created_at: datetime


class ZipRunOut(RunOut):
    """A run of an uploaded zip: the stored run, the member it was read from, whether it is new."""

    member: str = Field(..., description="Path of the run's (header) file inside the zip.")
    created: bool = Field(..., description="False when the same run was stored before: that run.")


class SkippedMember(BaseModel):
    member: str = Field(..., description="Path inside the zip.")
    reason: str = Field(..., description="Why it is not a run (not a run file, unreadable, a "
                        "zip inside the zip, a data file without its header).")


class ZipUploadOut(BaseModel):
    """What one uploaded `.zip` gave: every run in it, and the members that are not runs."""

    runs: list[ZipRunOut]
    skipped: list[SkippedMember]


# -- fits ------------------------------------------------------------------------------------

class PSOSettings(_Strict):
    """Swarm settings; anything left out takes the fitting engine's default."""

    particles: int | None = Field(None, ge=2, le=100_000, description="Swarm size.")
    iterations: int | None = Field(None, ge=1, le=1_000_000, description="Iteration budget per "
                                   "restart.")
    restarts: int | None = Field(None, ge=1, le=1000, description="Independent restarts.")
    seed: int | None = Field(None, ge=0, le=2**32 - 1, description="Seed the restarts derive "
                             "from (same seed, same result).")
    ftol: float | None = Field(None, ge=0, le=1, description="Stall stop: a restart ends when "
                               "its best cost improved by less than this (relative) over "
                               "stall_iterations iterations; 0 never stops early.")
    stall_iterations: int | None = Field(None, ge=1, le=1_000_000,
                                         description="Window of the stall stop.")


class Window(_Strict):
    """Time window of the objective, relative to brake onset (either end open when null)."""

    start_s: float | None = Field(None, ge=-1e6, le=1e6)
    stop_s: float | None = Field(None, ge=-1e6, le=1e6)


class FitRequest(_Strict):
    """What to fit: runs, model, swarm settings, optional window, bounds and fixed values."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={
        "examples": [{
            "run_ids": [RUN_ID_EXAMPLE],
            "model": "velocity",
            "compare": ["legacy"],
            "pso": {"particles": 40, "iterations": 200, "restarts": 3, "seed": 0},
            "window": {"start_s": 0.0, "stop_s": 9.0},
            "bounds": {"A22": [-60000.0, 60000.0]},
            "fixed": {},
        }]})

    run_ids: list[str] = Field(..., min_length=1, description="Ids of uploaded runs.")
    model: str = Field(DEFAULT_MODEL, description="Catalogue name (GET /models).")
    model_options: dict[str, Any] = Field(default_factory=dict,
                                          description="Model options, e.g. {\"fz_source\": "
                                          "\"load-transfer\"}.")
    compare: list[str] | None = Field(None, description="Models fitted beside it for the "
                                      "comparison (default: legacy).")
    pso: PSOSettings = Field(default_factory=PSOSettings)
    window: Window | None = None
    bounds: dict[str, tuple[float, float]] = Field(default_factory=dict,
                                                   description="Parameter -> [low, high].")
    fixed: dict[str, float] = Field(default_factory=dict, description="Parameter -> value held "
                                    "fixed.")
    weights: dict[str, float] = Field(default_factory=dict, description="Run id -> weight of its "
                                      "samples (default 1).")
    single_group: bool = Field(False, description="Fit all runs as one group even without "
                               "payloads.")
    cross_validate: bool = Field(True, description="Leave-one-speed-out cross-validation "
                                 "(and, with payload_model linear, leave-one-payload-out).")
    payload_model: Literal["per-load-case", "linear"] = Field(
        "per-load-case", description="`linear`: besides the per-load-case fits, one model across "
        "payloads whose every coefficient is a line in the semitrailer mass (tare + payload), "
        "fitted over all load cases and validated leave-one-payload-out; predictions of runs "
        "at payloads not fitted use it.")
    closed_loop: bool = Field(True, description="Run every fitted model (primary and compared) "
                              "in the closed loop of each load case, the model in place of the "
                              "semitrailer, and report how it behaves there (per run and per "
                              "load case); runs without the tractor's tyre forces are listed in "
                              "the warnings.")
    # the modes the loop implements (a mode added to the loop is accepted here without an edit)
    loop_mode: Literal[LOOP_MODES] = Field(  # type: ignore[valid-type]
        "tyre-forces", description="The closed loop's input mode: `tyre-forces`, the tractor "
        "driven by its recorded tyre longitudinal forces.")
    objective: Literal["equation-error", "output-error"] = Field(
        "equation-error", description="`equation-error`: the model scored on the recorded "
        "motion (least squares). `output-error`: then a particle swarm over the coefficients on "
        "the closed-loop cost (RMS of F_xh in the loop), seeded with the equation-error "
        "optimum and never worse in the loop than it; the reported coefficients are its.")
    output_error_speed_weight: float = Field(
        0.0, ge=0, le=1e9, description="Weight of the tractor speed's error in the "
        "output-error cost, N per m/s (0: F_xh alone).")

    @field_validator("run_ids")
    @classmethod
    def _unique(cls, v: list[str]) -> list[str]:
        # Linear: the list is only bounded by the 1 MiB body limit (~100 000 ids), and this runs
        # while the request is parsed, on the event loop.
        return list(dict.fromkeys(v))


class FitLinks(BaseModel):
    self: str
    report: dict[str, str] = Field(default_factory=dict, description="Format -> URL, once "
                                   "succeeded.")
    plots: list[str] = Field(default_factory=list, description="Plot URLs, once succeeded.")


class FitOut(BaseModel):
    """A fit job and, once succeeded, its report (the fitting engine's report object)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": FIT_ID_EXAMPLE, "status": "running", "progress": 0.42, "best_cost_rms_N": 1530.2,
        "error": None, "created_at": "2026-01-01T12:00:00Z", "started_at": "2026-01-01T12:00:01Z",
        "finished_at": None, "report": None, "run_ids": [RUN_ID_EXAMPLE],
        "cancel_requested": False,
        "progress_detail": {"load_case": 1, "n_load_cases": 3, "payload_kg": 20000.0,
                            "model": "velocity", "restart": 0, "iteration": 57},
        "links": {"self": f"/fits/{FIT_ID_EXAMPLE}", "report": {}, "plots": []},
    }]})

    id: str
    status: FitStatus
    progress: float = Field(..., ge=0, le=1, description="Share of the whole job done.")
    best_cost_rms_N: float | None = Field(None, description="While running: the best cost of the "
                                          "swarm at work; once succeeded: the RMS residual over "
                                          "all samples of all load cases (N).")
    error: str | None = Field(None, description="Why it failed, and what to change.")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    report: FitReport | None = Field(None, description="report.json once succeeded (its "
                                     "`load_transfer` is null here; GET /fits/{id}/report "
                                     "has it).")
    run_ids: list[str]
    request: dict[str, Any] = Field(default_factory=dict, description="The request as accepted.")
    cancel_requested: bool
    progress_detail: dict[str, Any] | None = None
    links: FitLinks


# -- analysis --------------------------------------------------------------------------------

class AnalysisRequest(_Strict):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False,
                              json_schema_extra={"examples": [{"run_ids": [RUN_ID_EXAMPLE]}]})

    run_ids: list[str] = Field(..., min_length=1)


class AnalysisOut(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "id": "a518a3ece157129b287deaa4326f17f3", "run_ids": [RUN_ID_EXAMPLE],
        "analysis": {"tare_kg": 8730.0, "grade_deg": 0.0, "runs": [{
            "name": "BR20080", "payload_kg": 20000.0, "speed_kmh": 80.0,
            "semitrailer_mass_kg": 28730.0, "peak_abs_hitch_fx_N": 74700.0,
            "peak_abs_load_transfer_N": 13300.0, "static_hitch_fz_N": 147100.0}],
            "trends": [], "warnings": []},
        "plots": ["/analysis/a518a3ece157129b287deaa4326f17f3/plots/peaks_vs_speed.png"],
    }]})

    id: str = Field(..., description="Addresses this analysis's plots: "
                    "/analysis/{id}/plots/{name}.png")
    run_ids: list[str]
    analysis: dict[str, Any] = Field(..., description="analysis.json")
    plots: list[str] = Field(default_factory=list, description="Plot URLs.")


# -- models ----------------------------------------------------------------------------------

class ModelParameter(BaseModel):
    name: str
    unit: str
    description: str
    linear: bool
    default_bounds: tuple[float, float] | None = Field(
        None, description="Data-derived default search bounds for the runs given in ?run_ids=.")


class ModelInfo(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "name": "velocity", "default": True,
        "description": "thesis Eq. 5, the new braking hitch model",
        "linear": True, "is_linear": True,
        "required_roles": ["speed", "accel", "displacement", "hitch_fz", "brake"],
        "required_channels": ["speed", "accel", "displacement", "hitch_fz", "brake"],
        "options": {"fz_source": "measured"},
        "parameters": [{"name": "A21", "unit": "N s/m", "description": "velocity coefficient",
                        "linear": True, "default_bounds": None}],
        "with_load_transfer": {"linear": False, "extra_parameters": [
            {"name": "K2", "unit": "-", "description": "load-transfer gain", "linear": False,
             "default_bounds": None}], "required_roles": ["speed", "accel", "displacement",
                                                          "brake"]},
        "default_bounds_rule": "±10 rms(F_xh) / rms(regressor) for each linear coefficient",
    }]})

    name: str
    default: bool = Field(False, description="The model a fit uses when it names none.")
    description: str
    linear: bool = Field(..., description="Linear in its coefficients.")
    is_linear: bool = Field(..., description="Same as `linear`.")
    parameters: list[ModelParameter]
    required_roles: list[str] = Field(..., description="Run roles it reads besides the target "
                                      "hitch_fx.")
    required_channels: list[str] = Field(..., description="Same as `required_roles`.")
    options: dict[str, Any] = Field(..., description="Every keyword option with its default.")
    with_load_transfer: dict[str, Any] | None = Field(
        None, description="What fz_source=\"load-transfer\" changes: linear, extra_parameters, "
        "required_roles.")
    default_bounds_rule: str


# -- health ----------------------------------------------------------------------------------

class DatabaseHealth(BaseModel):
    ok: bool
    backend: str
    revision: str | None = None
    error: str | None = None


class WorkerHealth(BaseModel):
    ok: bool
    configured: int
    running: int
    queued: int
    pool: str = Field(..., description="ok, broken (being restarted) or stopped")


class DirectoryHealth(BaseModel):
    path: str
    writable: bool = Field(..., description="One byte could be written, synced and removed.")
    free_bytes: int | None = Field(None, description="Free space of its file system.")
    error: str | None = Field(None, description="Why it cannot be written, and what to do.")


class StorageHealth(BaseModel):
    ok: bool = Field(..., description="Every directory (and the store) below is writable.")
    data_dir: DirectoryHealth
    database_dir: DirectoryHealth | None = Field(
        None, description="The SQLite database's directory, when it is not the data directory "
        "(absent for PostgreSQL, whose disk is the database server's).")
    store: DirectoryHealth | None = Field(
        None, description="The store of uploaded bytes, reports and plots "
        "(HITCHFIT_STORE_URL), when it is not the data directory: a shared directory or a "
        "bucket (`path` its URL; an object was put and deleted).")


class ExecutorHealth(BaseModel):
    backend: Literal["local", "dask"] = Field(..., description="local process pool or a Dask "
                                              "cluster (HITCHFIT_DASK_SCHEDULER)")
    scheduler: str | None = Field(None, description="The Dask scheduler's address")
    workers: int = Field(..., description="Worker processes (local) or Dask workers connected")
    worker_addresses: list[str] = Field(default_factory=list)
    versions: dict[str, str] = Field(..., description="This server's hitchfit, numpy, dask, "
                                     "distributed and Python versions")
    worker_versions: dict[str, dict[str, str]] = Field(
        default_factory=dict, description="Each Dask worker's versions, as last compared")
    ok: bool
    error: str | None = Field(None, description="Why fits are not sent (scheduler unreachable, "
                              "no workers, versions that differ)")


class Health(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "status": "ok", "version": "0.1.0",
        "database": {"ok": True, "backend": "sqlite", "revision": "0005", "error": None},
        "workers": {"ok": True, "configured": 2, "running": 1, "queued": 0, "pool": "ok"},
        "storage": {"ok": True, "data_dir": {"path": "/srv/hitchfit-data", "writable": True,
                                             "free_bytes": 52613349376, "error": None},
                    "database_dir": None},
        "executor": {"backend": "local", "scheduler": None, "workers": 2,
                     "worker_addresses": [], "versions": {
                         "python": "3.11", "hitchfit": "0.1.0", "numpy": "2.1.3",
                         "dask": "not installed", "distributed": "not installed"},
                     "worker_versions": {}, "ok": True, "error": None},
    }]})

    status: Literal["ok", "degraded"] = Field(
        ..., description="`degraded` with HTTP 503 when the database does not answer or the "
        "workers are down; `degraded` with HTTP 200 when only the storage cannot take writes "
        "(a full or read-only disk: restarting the server would not help).")
    version: str
    database: DatabaseHealth
    workers: WorkerHealth
    storage: StorageHealth
    executor: ExecutorHealth | None = None
