"""A ``POST /fits`` body as the engine's request: parse it into ``FitOptions``, describe the stored
runs as ``RunMeta``, apply the server's caps.

What a fit request may ask is the engine's decision (:func:`optim.options.check`, which the CLI
and the worker call too); this module only translates the HTTP shape (runs by id, ``pso`` and
``window`` sub-objects) and adds the server's own limits (``HITCHFIT_MAX_*``). It never touches a
run's bytes, so a bad request is refused before anything is queued.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from app.errors import OverCap, UnknownRuns
from app.settings import Settings
from app.tables import RunRow
from optim.options import (
    DEFAULT_MODEL,
    FitOptions,
    FitRequestError,
    RunMeta,
    check,
    roles_of_channels,
)

__all__ = ["check_run_count", "fit_options_from_request", "prepare", "require_runs", "run_meta"]


def check_run_count(run_ids: Sequence[str], settings: Settings, what: str = "fit") -> None:
    """Refuse a request naming more runs than HITCHFIT_MAX_RUNS_PER_FIT (checked before the
    runs are looked up, so a huge list costs no query)."""
    if len(run_ids) > settings.max_runs_per_fit:
        raise OverCap(f"{len(run_ids)} runs in one {what}, over the cap of "
                      f"{settings.max_runs_per_fit} (HITCHFIT_MAX_RUNS_PER_FIT); split the {what} "
                      "by load case", cap="HITCHFIT_MAX_RUNS_PER_FIT",
                      limit=settings.max_runs_per_fit, requested=len(run_ids))


def require_runs(run_ids: Sequence[str], rows: Mapping[str, RunRow]) -> None:
    """Refuse run ids that name no stored run."""
    missing = [i for i in run_ids if i not in rows]
    if missing:
        raise UnknownRuns(f"no run(s) {', '.join(missing)}; upload them first (POST /runs) or "
                          "pick ids from GET /runs", run_ids=missing)


def run_meta(row: RunRow) -> RunMeta:
    """What the engine's check needs of a stored run, from its row alone."""
    return RunMeta(name=row.name, payload_kg=row.payload_kg, speed_kmh=row.speed_kmh,
                   roles=roles_of_channels(row.channels_used or {}), source=row.id)


def fit_options_from_request(request: Mapping[str, Any], run_names: Mapping[str, str],
                             *, time_budget_s: float | None = None) -> FitOptions:
    """``FitOptions`` for a fit request body (``FitRequest`` as a dict).

    Parameters
    ----------
    request
        The request body.
    run_names
        Run id -> run name (weights are given by id over HTTP, by name to the engine).
    time_budget_s
        The server's wall-time budget of the whole job, if any.

    Raises
    ------
    FitRequestError
        Weights naming a run that is not in the request (field ``weights``).
    """
    kw: dict[str, Any] = {"model": request.get("model") or DEFAULT_MODEL,
                          "model_options": dict(request.get("model_options") or {})}
    if request.get("compare") is not None:
        kw["compare"] = tuple(request["compare"])
    for key, value in (request.get("pso") or {}).items():
        if value is not None:
            kw[key] = float(value) if key == "ftol" else int(value)
    window = request.get("window")
    if window:
        kw["window_s"] = (window.get("start_s"), window.get("stop_s"))
    if request.get("bounds"):
        kw["bounds"] = {k: (float(v[0]), float(v[1])) for k, v in request["bounds"].items()}
    if request.get("fixed"):
        kw["fixed"] = {k: float(v) for k, v in request["fixed"].items()}
    if request.get("weights"):
        unknown = [k for k in request["weights"] if k not in run_names]
        if unknown:
            raise FitRequestError(f"weights name run(s) {', '.join(unknown)} that are not in "
                                  "run_ids; weights are keyed by run id", field="weights",
                                  kind="weights")
        kw["weights"] = {run_names[k]: float(v) for k, v in request["weights"].items()}
    kw["single_group"] = bool(request.get("single_group", False))
    kw["cross_validate"] = bool(request.get("cross_validate", True))
    kw["payload_model"] = str(request.get("payload_model", "per-load-case"))
    kw["closed_loop"] = bool(request.get("closed_loop", True))
    kw["loop_mode"] = str(request.get("loop_mode") or "tyre-forces")
    kw["objective"] = str(request.get("objective") or "equation-error")
    kw["output_error_speed_weight"] = float(request.get("output_error_speed_weight") or 0.0)
    if time_budget_s is not None:
        kw["time_budget_s"] = float(time_budget_s)
    return FitOptions(**kw)


def _check_caps(options: FitOptions, rows: Sequence[RunRow], settings: Settings) -> None:
    for key, cap_name, cap in (("particles", "HITCHFIT_MAX_PARTICLES", settings.max_particles),
                               ("iterations", "HITCHFIT_MAX_ITERATIONS", settings.max_iterations),
                               ("restarts", "HITCHFIT_MAX_RESTARTS", settings.max_restarts)):
        value = getattr(options, key)
        if value > cap:
            raise OverCap(f"pso.{key} = {value} is over the cap of {cap} ({cap_name}); ask for "
                          f"fewer {key}", cap=cap_name, limit=cap, requested=value)
    samples = sum(r.n_samples for r in rows)
    p, i, r = options.particles, options.iterations, options.restarts
    work = float(p) * i * r * samples
    if work > settings.max_fit_work:
        raise OverCap(f"particles x iterations x restarts x samples = {p} x {i} x {r} x "
                      f"{samples} = {work:.3g}, over the cap of {settings.max_fit_work:.3g} "
                      "(HITCHFIT_MAX_FIT_WORK); use fewer particles, iterations or restarts, or "
                      "fewer or shorter runs", cap="HITCHFIT_MAX_FIT_WORK",
                      limit=settings.max_fit_work, requested=work)


def prepare(request: Mapping[str, Any], rows: Mapping[str, RunRow],
            settings: Settings) -> FitOptions:
    """The options of an accepted fit request, after every check that can be made before
    queueing (call :func:`check_run_count` first).

    Raises
    ------
    UnknownRuns, FitRequestError, OverCap
        Naming what to change.
    """
    run_ids = list(request["run_ids"])
    require_runs(run_ids, rows)
    ordered = [rows[i] for i in run_ids]
    options = fit_options_from_request(request, {i: rows[i].name for i in run_ids})
    check(options, [run_meta(r) for r in ordered])
    _check_caps(options, ordered, settings)
    return options
