"""What a fit request means: :class:`FitOptions` and the one check of a request against its runs.

Every front end (the service's ``POST /fits``, its worker, ``hitchfit fit``) parses its own input
into :class:`FitOptions` and describes its runs as :class:`RunMeta` (cheap: no samples needed),
then calls :func:`check`, so they all accept the same requests and refuse the rest with the same
:class:`FitRequestError`, which names the offending field. :func:`optim.fit.fit_runs` calls it
too, for callers that use the engine directly.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from model.closed_loop import MODES as CLOSED_LOOP_MODES
from model.hitch import HitchModel, get_model
from model.jsonsafe import json_safe
from model.run import DEFAULT_CHANNELS
from optim.result import FitInputError

if TYPE_CHECKING:
    from model.run import Run

__all__ = [
    "DEFAULT_MODEL",
    "FitOptions",
    "FitRequestError",
    "RunMeta",
    "build_model",
    "check",
    "check_run_names",
    "compare_model",
    "group_by_payload",
    "roles_of_channels",
]

DEFAULT_MODEL = "velocity"
"""The catalogue model fitted when a request names none."""

PARAM_MAGNITUDE_LIMIT = 1e9
"""Largest |value| of a fixed parameter or a bound, in the parameter's SI unit (docs/limits.md)."""

WEIGHT_RANGE = (1e-6, 1e6)
"""A run's weight is 0 (left out) or inside this range (docs/limits.md)."""

# Run attribute -> the role whose channel fills it (only the roles models read).
_ROLE_ATTRIBUTES = {
    "hitch_fx": "hitch_fx_N",
    "hitch_fz": "hitch_fz_N",
    "speed": "speed_mps",
    "accel": "accel_mps2",
    "displacement": "displacement_m",
    "brake": "brake_MPa",
    "trailer_speed": "trailer_speed_mps",
    "trailer_accel": "trailer_accel_mps2",
}


class FitRequestError(FitInputError):
    """A fit request the engine refuses, before any work.

    Attributes
    ----------
    field
        The request field at fault (``model``, ``compare``, ``model_options``, ``bounds``,
        ``fixed``, ``weights``, ``window_s``, ``particles``, ..., ``runs``, ``payload_kg``,
        ``channels``).
    kind
        Short slug of the kind of refusal (``unknown-model``, ``bounds``, ``no-payload``, ...).
    details
        Extra members naming what is at fault (``run``, ``roles``, ...).
    """

    def __init__(self, message: str, *, field: str, kind: str, **details: Any):
        super().__init__(message)
        self.field = field
        self.kind = kind
        self.details = details


@dataclass(frozen=True)
class RunMeta:
    """What :func:`check` needs to know of a run: no samples, so a stored row can give it.

    Attributes
    ----------
    name
        The run's name (reports and weights are keyed by it).
    payload_kg, speed_kmh
        Its load case (``None``: unknown).
    roles
        The roles its channels fill (``None``: not known here; the engine then checks the
        channels as it reads them and names the file's channel).
    source
        How the caller names the run in messages (a run id, a file path), if not by its name.
    """

    name: str
    payload_kg: float | None = None
    speed_kmh: float | None = None
    roles: frozenset[str] | None = None
    source: str | None = None

    @classmethod
    def of_run(cls, run: Run, *, source: str | None = None,
               with_roles: bool = True) -> RunMeta:
        """The description of a loaded :class:`~model.run.Run`."""
        roles = None
        if with_roles:
            roles = frozenset(r for r, attr in _ROLE_ATTRIBUTES.items()
                              if getattr(run, attr, None) is not None)
        return cls(name=run.name, payload_kg=run.payload_kg, speed_kmh=run.speed_kmh,
                   roles=roles, source=source)

    @property
    def label(self) -> str:
        return f"{self.name} ({self.source})" if self.source else self.name


def roles_of_channels(channels: Iterable[str]) -> frozenset[str]:
    """The roles a run fills given the roles its file has channels for (as stored with a run):
    a run derives acceleration (when the file has none) and displacement from its speed."""
    roles = set(channels)
    if "speed" in roles:
        roles |= {"accel", "displacement"}
    return frozenset(roles)


@dataclass(frozen=True)
class FitOptions:
    """How to fit.

    Attributes
    ----------
    model, model_options
        Catalogue name and options (``fz_source``, ...) of the primary model.
    compare
        Models also fitted on the same runs, for the comparison (default the thesis's old model).
        The primary's options are passed to them when they accept them.
    particles, iterations, restarts, seed
        Swarm size, iteration budget per restart, independent restarts, and the seed they derive
        from.
    window_s
        ``(start, stop)`` in seconds relative to brake onset (either ``None`` for open).
    bounds
        Parameter name -> ``(low, high)`` overriding the data-derived bounds.
    fixed
        Parameter name -> value held fixed (removed from the search).
    weights
        Run name -> weight of its samples in the objective (default 1).
    single_group
        Fit all runs as one group even without payloads.
    cross_validate
        Leave-one-speed-out cross-validation within each load case.
    time_budget_s
        Wall-time budget of the whole job (``None``: iterations only): every load case's
        primary fit, compared models and cross-validation folds with all their restarts, and the
        work between them. It is shared out as the job goes (see ``optim.budget.Job``); when it
        cuts a search short the report says so in a warning.
    ftol, stall_iterations
        Stall stop: a restart ends when its best cost improved by no more than ``ftol``
        (relative) over ``stall_iterations`` iterations.
    polish
        Local least-squares refinement from the PSO best (also gives the standard errors).
    method
        ``"auto"``, ``"full"`` (PSO over every free parameter) or ``"separable"`` (PSO over the
        nonlinear parameters, least squares for the linear ones per particle). ``"auto"`` uses
        sufficient statistics for linear models and
        :data:`optim.objective.DEFAULT_NONLINEAR_METHOD` for nonlinear ones.
    search_space
        ``"whitened"`` (linear coefficients rotated and scaled by the data's normal matrix,
        nonlinear ones box-scaled; see :func:`optim.pso.whitened_space`) or ``"box"`` (every
        bound mapped to [-1, 1]).
    payload_model
        ``"per-load-case"``: one fit per payload. ``"linear"``: besides those, one model across
        payloads whose every linear coefficient is a line in the semitrailer mass
        (:class:`model.hitch.across_payload.AcrossPayloadModel`), fitted jointly over every load
        case and validated leave-one-payload-out (:mod:`optim.across_payload`).
    closed_loop
        Run every fitted model (the primary and each compared one) in the closed loop of each
        load case and report how it behaves there (``docs/closed-loop.md``); runs without the
        loop's inputs are listed in the warnings, never a failed fit.
    loop_mode
        The closed loop's input mode (:data:`model.closed_loop.MODES`, ``"tyre-forces"``).
    objective
        ``"equation-error"``: the model scored on the recorded motion (least squares).
        ``"output-error"``: then a swarm over the coefficients on the closed-loop cost, seeded
        with the equation-error optimum and never worse in the loop than it
        (:mod:`optim.output_error`); the reported coefficients are its.
    output_error_speed_weight
        Weight of the speed error in the output-error cost, N per m/s (0: F_xh alone).
    """

    model: str = DEFAULT_MODEL
    model_options: Mapping[str, Any] = field(default_factory=dict)
    compare: tuple[str, ...] = ("legacy",)
    particles: int = 40
    iterations: int = 200
    restarts: int = 3
    seed: int = 0
    window_s: tuple[float | None, float | None] | None = None
    bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    fixed: Mapping[str, float] = field(default_factory=dict)
    weights: Mapping[str, float] = field(default_factory=dict)
    single_group: bool = False
    cross_validate: bool = True
    time_budget_s: float | None = None
    ftol: float = 1e-5
    stall_iterations: int = 20
    polish: bool = True
    method: str = "auto"
    search_space: str = "whitened"
    payload_model: str = "per-load-case"
    closed_loop: bool = True
    loop_mode: str = "tyre-forces"
    objective: str = "equation-error"
    output_error_speed_weight: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe settings (for the report, and to store a request; see :meth:`from_dict`)."""
        from optim import pso  # the swarm's constants; imported late, it loads pyswarms

        return {
            "model": self.model,
            "model_options": {k: json_safe(v) for k, v in dict(self.model_options).items()},
            "compare": list(self.compare),
            "particles": self.particles,
            "iterations": self.iterations,
            "restarts": self.restarts,
            "seed": self.seed,
            "window_s": None if self.window_s is None else list(self.window_s),
            "bounds": {k: [float(v[0]), float(v[1])] for k, v in dict(self.bounds).items()},
            "fixed": {k: float(v) for k, v in dict(self.fixed).items()},
            "weights": {k: float(v) for k, v in dict(self.weights).items()},
            "single_group": self.single_group,
            "cross_validate": self.cross_validate,
            "time_budget_s": self.time_budget_s,
            "ftol": self.ftol,
            "stall_iterations": self.stall_iterations,
            "polish": self.polish,
            "method": self.method,
            "search_space": self.search_space,
            "payload_model": self.payload_model,
            "closed_loop": self.closed_loop,
            "loop_mode": self.loop_mode,
            "objective": self.objective,
            "output_error_speed_weight": float(self.output_error_speed_weight),
            "pso_constants": dict(pso.CLERC),
            "bh_strategy": "intermediate",
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FitOptions:
        """Options from :meth:`to_dict` output (or a JSON request); informational keys
        (``pso_constants``, ``bh_strategy``) are ignored, unknown ones refused.

        Raises
        ------
        FitInputError
            An unknown key.
        """
        info = {"pso_constants", "bh_strategy"}
        fields = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - fields - info)
        if unknown:
            raise FitInputError(f"unknown fit option(s) {', '.join(unknown)}; known: {', '.join(sorted(fields))}")
        kw = {k: v for k, v in d.items() if k in fields}
        if "compare" in kw:
            kw["compare"] = tuple(kw["compare"])
        if kw.get("window_s") is not None:
            kw["window_s"] = tuple(kw["window_s"])
        if "bounds" in kw:
            kw["bounds"] = {k: (float(v[0]), float(v[1])) for k, v in kw["bounds"].items()}
        return cls(**kw)


# -- the check -------------------------------------------------------------------------------


def build_model(name: str, options: Mapping[str, Any], *, field: str = "model") -> HitchModel:
    """The catalogue model ``name`` with ``options``.

    Raises
    ------
    FitRequestError
        An unknown name (listing the known ones) or options the model does not take.
    """
    try:
        return get_model(name, **dict(options))
    except KeyError as exc:
        raise FitRequestError(str(exc.args[0]) if exc.args else str(exc), field=field,
                              kind="unknown-model") from None
    except (TypeError, ValueError) as exc:
        raise FitRequestError(f"bad options {dict(options)} for model {name!r}: {exc}",
                              field="model_options", kind="model-options") from None


def compare_model(name: str, options: Mapping[str, Any]) -> tuple[HitchModel, str | None]:
    """A compared model with the primary's options if it takes them, else with none (and a note
    saying so)."""
    if options:
        try:
            return get_model(name, **dict(options)), None
        except KeyError as exc:
            raise FitRequestError(str(exc.args[0]) if exc.args else str(exc), field="compare",
                                  kind="unknown-model") from None
        except (TypeError, ValueError):
            note = f"compared model {name!r} does not take the options {dict(options)}; fitted with its defaults"
            return build_model(name, {}, field="compare"), note
    return build_model(name, {}, field="compare"), None


def check_run_names(runs: Sequence[RunMeta]) -> None:
    """Refuse two runs of one name (a fit reports, and weights runs, by name).

    Raises
    ------
    FitRequestError
        Naming both runs (by :attr:`RunMeta.source` where the caller gave one).
    """
    seen: dict[str, RunMeta] = {}
    for r in runs:
        if r.name in seen:
            first = seen[r.name]
            which = (f"runs {first.source} and {r.source} are both" if first.source and r.source
                     else "several runs are")
            raise FitRequestError(f"{which} named {r.name!r}; a fit reports per run name: give "
                                  "each run its own name", field="runs",
                                  kind="duplicate-run-name", run=r.name)
        seen[r.name] = r


def _check_settings(options: FitOptions) -> None:
    def bad(what: str, message: str) -> FitRequestError:
        return FitRequestError(message, field=what, kind="options")

    if options.particles < 2:
        raise bad("particles", f"particles must be at least 2, got {options.particles}")
    if options.iterations < 1:
        raise bad("iterations", f"iterations must be at least 1, got {options.iterations}")
    if options.restarts < 1:
        raise bad("restarts", f"restarts must be at least 1, got {options.restarts}")
    if options.stall_iterations < 1:
        raise bad("stall_iterations",
                  f"stall_iterations must be at least 1, got {options.stall_iterations}")
    if options.time_budget_s is not None and not options.time_budget_s > 0:
        raise bad("time_budget_s", f"time_budget_s must be positive, got {options.time_budget_s}")
    if options.method not in ("auto", "full", "separable"):
        raise bad("method", f"unknown method {options.method!r}; expected auto, full or separable")
    if options.search_space not in ("whitened", "box"):
        raise bad("search_space",
                  f"unknown search_space {options.search_space!r}; expected whitened or box")
    if not isinstance(options.closed_loop, bool):
        raise bad("closed_loop", f"closed_loop must be true or false, got {options.closed_loop!r}")
    if options.objective not in OBJECTIVES:
        raise bad("objective", f"unknown objective {options.objective!r}; expected "
                  f"{' or '.join(OBJECTIVES)}")
    if options.loop_mode not in LOOP_MODES:
        raise bad("loop_mode", f"unknown loop_mode {options.loop_mode!r}; expected "
                  f"{' or '.join(LOOP_MODES)}")
    sw = options.output_error_speed_weight
    if not (isinstance(sw, int | float) and np.isfinite(sw) and 0 <= sw <= PARAM_MAGNITUDE_LIMIT):
        raise bad("output_error_speed_weight", "output_error_speed_weight must be a finite number "
                  f"from 0 to {PARAM_MAGNITUDE_LIMIT:g} N per m/s, got {sw!r}")
    if options.objective == "output-error" and not options.closed_loop:
        raise bad("closed_loop", "objective 'output-error' fits in the closed loop: it cannot be "
                  "combined with closed_loop false")
    if options.window_s is not None:
        w = tuple(options.window_s)
        if len(w) != 2:
            raise FitRequestError(f"window_s must be (start, stop) in s after brake onset, got {w}",
                                  field="window_s", kind="window")
        if w[0] is not None and w[1] is not None and not w[1] > w[0]:
            raise FitRequestError(f"window_s stop {w[1]} s must be after start {w[0]} s",
                                  field="window_s", kind="window")


def _check_weights(options: FitOptions, names: Sequence[str]) -> None:
    unknown = sorted(set(options.weights) - set(names))
    if unknown:
        raise FitRequestError(
            f"weights name unknown run(s) {', '.join(map(repr, unknown))}; runs: {', '.join(names)}",
            field="weights", kind="weights")
    lo, hi = WEIGHT_RANGE
    for k, v in options.weights.items():
        if not (np.isfinite(v) and v >= 0):
            raise FitRequestError(f"weight of run {k!r} must be a finite number >= 0, got {v}",
                                  field="weights", kind="weights")
        if v != 0 and not lo <= v <= hi:
            # beyond this spread the weighted normal matrix loses every digit of the lighter runs
            raise FitRequestError(f"weight of run {k!r} is {v:g}: a weight is 0 (run left out) or "
                                  f"between {lo:g} and {hi:g} (docs/limits.md)",
                                  field="weights", kind="weights")


def _check_params(model: HitchModel, options: FitOptions) -> None:
    names = model.param_names
    for what, mapping in (("bounds", options.bounds), ("fixed", options.fixed)):
        unknown = sorted(set(mapping) - set(names))
        if unknown:
            raise FitRequestError(
                f"{what} name unknown parameter(s) {', '.join(unknown)} of model {model.name!r}; "
                f"its parameters: {', '.join(names)}", field=what, kind="unknown-parameter")
    for k, (lo, hi) in options.bounds.items():
        if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
            raise FitRequestError(f"bounds of {k} are ({lo}, {hi}): they must be finite, the low "
                                  "bound below the high one", field="bounds", kind="bounds")
    for k, v in options.fixed.items():
        if not np.isfinite(v):
            raise FitRequestError(f"fixed value of {k} must be finite, got {v}", field="fixed",
                                  kind="bounds")
    by_name = {q.name: q for q in model.parameters}
    for k, v in options.fixed.items():
        if not by_name[k].in_domain(v):
            raise FitRequestError(f"fixed value of {k} is {v:g}; model {model.name!r} is defined "
                                  f"for {by_name[k].domain_text()} only", field="fixed",
                                  kind="bounds")
    for k, (lo, hi) in options.bounds.items():
        if not (by_name[k].in_domain(lo) and by_name[k].in_domain(hi)):
            raise FitRequestError(f"bounds of {k} are ({lo:g}, {hi:g}), beyond the values model "
                                  f"{model.name!r} is defined for ({by_name[k].domain_text()})",
                                  field="bounds", kind="bounds")
    limit = PARAM_MAGNITUDE_LIMIT
    for what, values in (("bounds", [(k, b) for k, lh in options.bounds.items() for b in lh]),
                         ("fixed", list(options.fixed.items()))):
        for k, v in values:
            if abs(v) > limit:
                raise FitRequestError(
                    f"{what} of {k}: {v:g} is beyond any hitch model; |value| <= {limit:g} in "
                    f"{k}'s SI unit (docs/limits.md)", field=what, kind="bounds")
    both = sorted(set(options.bounds) & set(options.fixed))
    if both:
        raise FitRequestError(f"{', '.join(both)} both bounded and fixed; give each parameter "
                              "bounds or a fixed value, not both", field="fixed", kind="bounds")
    if len(options.fixed) >= len(names):
        raise FitRequestError(f"every parameter of {model.name!r} is fixed; nothing left to fit",
                              field="fixed", kind="bounds")


def _check_payloads(runs: Sequence[RunMeta], single_group: bool) -> None:
    if single_group:
        return
    missing = [r.name for r in runs if r.payload_kg is None]
    if missing:
        raise FitRequestError(
            f"no payload for {', '.join(missing)}: run(s) {', '.join(map(repr, missing))} cannot "
            "be grouped into load cases without a payload; name the file BRmmsss (e.g. BR20080 = "
            "20 000 kg at 80 km/h), list its payload_kg in a manifest.json beside it, give "
            "payload_kg (CLI --payload-kg, upload form field payload_kg), or fit all runs as one "
            "group (single_group=True, CLI --single-group)",
            field="payload_kg", kind="no-payload", runs=missing)


def _check_roles(runs: Sequence[RunMeta], models: Sequence[HitchModel]) -> None:
    for r in runs:
        if r.roles is None:
            continue
        for model in models:
            needed = dict.fromkeys(("hitch_fx", *model.required_roles()))
            lacking = [role for role in needed if role not in r.roles]
            if lacking:
                channels = ", ".join(f"{role} (by default the file's {DEFAULT_CHANNELS[role]})"
                                     if role in DEFAULT_CHANNELS else role for role in lacking)
                raise FitRequestError(
                    f"run {r.label} has no channel for {channels}, which model {model.name!r} "
                    "needs; give the file's channel for each role (upload field channel_map, "
                    "e.g. {\"hitch_fx\": \"Fx_H2\"}; CLI --channel hitch_fx=Fx_H2)",
                    field="channels", kind="missing-channel", run=r.name, source=r.source,
                    roles=lacking)


def check(options: FitOptions, runs: Sequence[RunMeta]) -> HitchModel:
    """Every check of a fit request that needs no samples; returns the primary model.

    Parameters
    ----------
    options
        The request.
    runs
        The runs to fit, in order.

    Returns
    -------
    HitchModel
        The primary model, built with ``options.model_options``.

    Raises
    ------
    FitRequestError
        No runs, two runs of one name, an unknown model (primary or compared) or bad model
        options, bad swarm settings or window, unknown or bad bounds, fixed values or weights,
        a run without payload (unless ``single_group``), a run without a channel a model needs
        (where :attr:`RunMeta.roles` is known). The error's ``field`` names the request field.
    """
    if not runs:
        raise FitRequestError("no runs to fit", field="runs", kind="no-runs")
    check_run_names(runs)
    model = build_model(options.model, options.model_options)
    compared = [compare_model(name, options.model_options)[0]
                for name in dict.fromkeys(options.compare) if name != options.model]
    _check_settings(options)
    _check_weights(options, [r.name for r in runs])
    _check_params(model, options)
    _check_payloads(runs, options.single_group)
    _check_payload_model(options, model, runs)
    _check_roles(runs, [model, *compared])
    return model


OBJECTIVES = ("equation-error", "output-error")
"""The values of :attr:`FitOptions.objective`."""

LOOP_MODES = CLOSED_LOOP_MODES
"""The values of :attr:`FitOptions.loop_mode`: the input modes the closed loop implements."""

PAYLOAD_MODELS = ("per-load-case", "linear")
"""The values of :attr:`FitOptions.payload_model`."""


def _check_payload_model(options: FitOptions, model: HitchModel, runs: Sequence[RunMeta]) -> None:
    if options.payload_model not in PAYLOAD_MODELS:
        raise FitRequestError(f"unknown payload_model {options.payload_model!r}; expected "
                              f"{' or '.join(PAYLOAD_MODELS)}", field="payload_model",
                              kind="options")
    if options.payload_model == "per-load-case":
        return
    if options.single_group:
        raise FitRequestError("payload_model 'linear' fits a line across the payloads of the "
                              "runs; it cannot be combined with single_group", field="payload_model",
                              kind="options")
    if model.n_static_nonlinear:
        raise FitRequestError(f"payload_model 'linear' needs a model whose design columns do not "
                              f"depend on nonlinear parameters; {model.name!r} has some",
                              field="payload_model", kind="options")
    payloads = sorted({round(float(r.payload_kg), 6) for r in runs if r.payload_kg is not None})
    if len(payloads) < 2:
        raise FitRequestError(
            f"payload_model 'linear' needs runs of at least two payloads to fit a line through "
            f"them; these runs have {', '.join(f'{p:g} kg' for p in payloads) or 'none'}",
            field="payload_model", kind="options")


def group_by_payload(runs: Sequence[Run], *, single_group: bool = False) -> list[tuple[float | None, list[Run]]]:
    """``[(payload_kg, runs)]`` ascending by payload; one group of all runs if ``single_group``.

    Raises
    ------
    FitRequestError
        No runs, or a run without payload (unless ``single_group``), saying how to give one.
    """
    if not runs:
        raise FitRequestError("no runs to fit", field="runs", kind="no-runs")
    if single_group:
        payloads = {r.payload_kg for r in runs}
        return [(payloads.pop() if len(payloads) == 1 else None, list(runs))]
    _check_payloads([RunMeta(r.name, r.payload_kg) for r in runs], single_group)
    groups: dict[float, list[Run]] = {}
    for r in runs:
        key = next((k for k in groups if abs(k - r.payload_kg) < 1e-6), float(r.payload_kg))
        groups.setdefault(key, []).append(r)
    return [(k, groups[k]) for k in sorted(groups)]
