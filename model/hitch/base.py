"""The base class of every hitch model and its evaluation engine.

A model maps a run's recorded inputs (speed, acceleration, displacement, vertical hitch force,
brake signal) and a coefficient vector to the predicted longitudinal hitch force F_xh (N), for a
whole swarm of coefficient vectors at once. :class:`HitchModel` does the work every model shares:
the F_zh source (measured, or the load-transfer equations with ``K2``), the design matrix and its
K2 dependence, the evaluation of a swarm (with output dynamics through FFT convolution), and
data-scaled search bounds. A subclass says only what is its own: its terms, its dynamics, and
what the fit report should know about it (the "subclass hooks" and "what the fit and the report
need to know" sections of the class).

Conventions
-----------
``theta`` is always ``(n_particles, n_params)`` in the order of :attr:`HitchModel.param_names`:
the linear coefficients first, then the model's own nonlinear parameters (``tau``, ``zeta``), then
``K2``. Predictions are ``(n_particles, n_samples)``. For fixed nonlinear parameters the prediction
is linear in the rest, and :meth:`HitchModel.design` gives the design matrix so that
``predict(theta) == design(theta_nl) @ theta_lin``; optimisers use that for sufficient
statistics, least-squares oracles and separable fits.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import scipy.fft

from model.errors import RunFormatError
from model.hitch.inputs import RunInputs, StepKernel
from model.hitch.lag import apply_response
from model.load_transfer import load_transfer_N, static_hitch_fz_N
from model.run import Run
from model.vehicle import DEFAULT_TRAILER_TARE_KG, TABLE1, VehicleParams, semitrailer_mass_kg

__all__ = [
    "FZ_SOURCES",
    "DerivedQuantity",
    "HitchModel",
    "IdentifiedCombination",
    "LoopForm",
    "Nesting",
    "Parameter",
]

FZ_SOURCES = ("measured", "load-transfer")
"""Where a model takes the vertical hitch force F_zh from."""

K2_BOUNDS = (0.0, 3.0)
"""Search range of K2: 0 is no load transfer, 1 the rigid-body value; up to 3 lets it absorb the
trailer-brake moment term the thesis drops (docs/domain.md, "Load transfer") and pitch
dynamics."""


@dataclass(frozen=True)
class Parameter:
    """One coefficient of a hitch model.

    Attributes
    ----------
    name
        As in the thesis where it has one (``A21``, ``O_ff``).
    unit
        SI unit of the coefficient, e.g. ``"N s/m"`` for A21.
    description
        What the term stands for physically.
    linear
        Whether the prediction is linear in it.
    domain
        ``(low, high)``: the values the model is defined for, ``low`` included unless
        ``domain_open_low`` (a lag's damping must be positive, its delay not negative). A fixed
        value or a bound outside it is refused before the fit (:func:`optim.options.check`).
    domain_open_low
        Whether ``low`` itself is outside the domain.
    """

    name: str
    unit: str
    description: str
    linear: bool = True
    domain: tuple[float, float] = (-math.inf, math.inf)
    domain_open_low: bool = False

    def in_domain(self, value: float) -> bool:
        """Whether the model is defined at ``value`` of this parameter."""
        low, high = self.domain
        return (value > low if self.domain_open_low else value >= low) and value <= high

    def domain_text(self) -> str:
        """The domain in words, for messages."""
        low, high = self.domain
        parts = [f"{'>' if self.domain_open_low else '>='} {low:g}"] if math.isfinite(low) else []
        parts += [f"<= {high:g}"] if math.isfinite(high) else []
        return f"{self.name} {' and '.join(parts)}" if parts else f"{self.name} any finite value"


@dataclass(frozen=True)
class IdentifiedCombination:
    """A function of two parameters the data determine when the two are not separately
    identified (strongly correlated), reported among a fit's derived quantities.

    Attributes
    ----------
    name, unit, description
        As the report shows it.
    of
        The two parameter names, in the model's order.
    value
        Value from the two parameters' values (an array of two).
    gradient
        Its gradient by the two, for the delta-method standard error.
    note
        ``note(correlation, value, std_error or None)``: the warning given for the pair instead
        of the generic "these two are correlated".
    """

    name: str
    unit: str
    description: str
    of: tuple[str, str]
    value: Callable[[np.ndarray], float]
    gradient: Callable[[np.ndarray], np.ndarray]
    note: Callable[[float, float, float | None], str]


@dataclass(frozen=True)
class DerivedQuantity:
    """A function of a model's parameters reported beside them in every fit (e.g. the lag's
    natural frequency ``2 zeta / tau``), with a delta-method standard error.

    Attributes
    ----------
    name, unit, description
        As the report shows it.
    of
        The parameter names it depends on, in the model's order.
    value
        Value from those parameters' values (an array in ``of`` order); may be infinite.
    gradient
        Its gradient by them (NaN where it has none, e.g. at an infinite value).
    """

    name: str
    unit: str
    description: str
    of: tuple[str, ...]
    value: Callable[[np.ndarray], float]
    gradient: Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Nesting:
    """A simpler model this model contains, and where.

    Attributes
    ----------
    model
        The simpler model, built with the same F_zh options.
    embed
        ``embed(theta_simple)``: ``(P, simple.n_params)`` -> ``(P, n_params)``, the parameter
        vectors of this model that predict exactly what the simpler model predicts.
    where
        In words, e.g. ``"no lag: tau = 0"``.
    """

    model: HitchModel
    embed: Callable[[np.ndarray], np.ndarray]
    where: str


@dataclass(frozen=True)
class LoopForm:
    """How the closed loop (:mod:`model.closed_loop`) evaluates a model's static force fast.

    ``F_static = sum_b w_b(a) (theta_run[blocks[b]] . columns(signals, F_zh))``: one or two
    blocks of design columns that are **affine** in the tractor's speed, displacement,
    acceleration and F_zh (the loop verifies this once at set-up and otherwise falls back to its
    generic per-step path), with one block weighted 1, or two weighted ``w(a)`` and
    ``1 - w(a)``. The loop then evaluates the columns once per load case at unit states and
    contracts them with the coefficients before its time loop; a step is a handful of array
    operations. Output dynamics are not part of the form: the loop applies them itself.

    Attributes
    ----------
    columns
        ``columns(signals, fz_N) -> (n, m)`` as :meth:`HitchModel._columns`.
    roles
        The roles ``columns`` reads.
    blocks
        Per block, ``(m,)`` positions in the run's coefficient vector (below) of the
        coefficients of the columns.
    weight
        ``None`` for one block; for two, ``weight(a) -> (w, dw/da)``, the first block's weight.
    logistic_width_mps2
        When ``weight`` is the logistic ``1 / (1 + exp(a / width))`` (two-mode's), its width: the
        compiled loop evaluates that blend itself. ``None`` for any other weight, which the
        generic per-step loop evaluates through ``weight``.
    coefficient_map
        ``None`` when the run's coefficient vector is the model's linear coefficients; else
        ``coefficient_map(run) -> (n_linear, k)`` matrix ``M`` with the run's coefficients
        ``theta_lin @ M`` (a model whose coefficients depend on the run, e.g. on its payload).
    """

    columns: Callable[[Mapping[str, np.ndarray], np.ndarray], np.ndarray]
    roles: tuple[str, ...]
    blocks: tuple[np.ndarray, ...]
    weight: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
    logistic_width_mps2: float | None = None
    coefficient_map: Callable[[Run], np.ndarray] | None = None


def _as_vehicle(vehicle: VehicleParams | Mapping[str, float] | None) -> VehicleParams:
    if vehicle is None:
        return TABLE1
    if isinstance(vehicle, VehicleParams):
        return vehicle
    if isinstance(vehicle, Mapping):
        known = {f.name for f in dataclasses.fields(VehicleParams)}
        unknown = sorted(set(vehicle) - known)
        if unknown:
            raise ValueError(f"unknown vehicle parameter(s) {', '.join(unknown)}; "
                             f"known: {', '.join(sorted(known))}")
        return VehicleParams(**{k: float(v) for k, v in vehicle.items()})
    raise TypeError(f"vehicle must be VehicleParams or a mapping, not {type(vehicle).__name__}")


class HitchModel(ABC):
    """Base class of the catalogue.

    Parameters
    ----------
    fz_source
        ``"measured"``: F_zh from the run's ``hitch_fz`` channel. ``"load-transfer"``: F_zh from
        thesis Eq. 1-2 with the semitrailer mass tare + the run's payload, a_x2 the run's trailer
        acceleration where it has one, else the tractor's; adds the nonlinear parameter ``K2``.
    vehicle
        Vehicle parameters for the load-transfer F_zh (default thesis Table 1; its ``m2_kg`` is
        replaced per run by tare + payload). A mapping of field values is accepted (from JSON).
    trailer_tare_kg
        Semitrailer tare for the load-transfer F_zh.
    grade_deg
        Road grade (deg, uphill positive) for the load-transfer F_zh; runs carry none.
    """

    name: str = ""
    description: str = ""

    def __init__(
        self,
        *,
        fz_source: str = "measured",
        vehicle: VehicleParams | Mapping[str, float] | None = None,
        trailer_tare_kg: float = DEFAULT_TRAILER_TARE_KG,
        grade_deg: float = 0.0,
    ) -> None:
        if fz_source not in FZ_SOURCES:
            raise ValueError(f"fz_source must be one of {', '.join(FZ_SOURCES)}, not {fz_source!r}")
        self.fz_source = fz_source
        self.vehicle = _as_vehicle(vehicle)
        self.trailer_tare_kg = float(trailer_tare_kg)
        self.grade_deg = float(grade_deg)
        k2 = (Parameter("K2", "1", "load-transfer uncertainty compensator (thesis Eq. 1) inside "
                        "the computed F_zh", linear=False),) if self.uses_load_transfer else ()
        self.parameters: tuple[Parameter, ...] = (
            *self._linear_parameters(), *self._dynamic_parameters(),
            *self._static_nonlinear_parameters(), *k2)
        names = self.param_names
        if len(set(names)) != len(names):
            raise ValueError(f"model {self.name!r} has duplicate parameter names: {names}")

    # -- subclass hooks --------------------------------------------------------------------
    @abstractmethod
    def _linear_parameters(self) -> tuple[Parameter, ...]:
        """The linear coefficients, in the order of the design columns."""

    @abstractmethod
    def _column_roles(self) -> tuple[str, ...]:
        """Run roles :meth:`_columns` reads (F_zh excluded: the base class supplies it)."""

    def _columns(self, signals: Mapping[str, np.ndarray], fz_N: np.ndarray) -> np.ndarray:
        """Design columns ``(n_samples, n_linear)`` from the role signals and an F_zh ``(n,)``.

        Must be affine in ``fz_N``: the base class derives the K2 dependence from two calls.
        Every model implements it, except one with static nonlinear parameters, which implements
        :meth:`_nonlinear_columns` instead.
        """
        raise NotImplementedError(f"model {self.name!r} defines no design columns (_columns)")

    def _static_nonlinear_parameters(self) -> tuple[Parameter, ...]:
        """Nonlinear parameters inside the design columns (after the dynamics, before ``K2``),
        such as a saturation level; a model with any implements :meth:`_nonlinear_columns` and
        :meth:`_static_nonlinear_bounds`."""
        return ()

    def _nonlinear_columns(self, signals: Mapping[str, np.ndarray], fz_N: np.ndarray,
                           theta_s: np.ndarray) -> np.ndarray:
        """Design columns ``(P, n_samples, n_linear)`` at the static nonlinear values
        ``theta_s`` ``(P, m)``, for F_zh ``(P, n_samples)``, for the whole swarm at once."""
        raise NotImplementedError(f"model {self.name!r} has static nonlinear parameters but no "
                                  "_nonlinear_columns")

    def _static_nonlinear_bounds(self, runs: Sequence[Run]) -> tuple[np.ndarray, np.ndarray]:
        return np.empty(0), np.empty(0)

    def _dynamic_parameters(self) -> tuple[Parameter, ...]:
        """Nonlinear parameters of the model's own dynamics (before ``K2``)."""
        return ()

    def _dynamic_bounds(self, runs: Sequence[Run]) -> tuple[np.ndarray, np.ndarray]:
        return np.empty(0), np.empty(0)

    def response_kernel(self, theta_dyn: np.ndarray, dt_s: float, n: int) -> np.ndarray | None:
        """Step kernel ``(P, n)`` of the model's output dynamics, or ``None`` for none.

        The kernel fixes the discretisation (see :func:`apply_response`). The output is
        ``apply_response(u, kernel)`` of the static prediction ``u``; a kernel depends on the run
        only through ``dt_s``, so runs of one sample rate share one.
        """
        return None

    def _option_dict(self) -> dict[str, Any]:
        """Options of the subclass (besides the F_zh ones), for :meth:`options`."""
        return {}

    def loop_form(self) -> LoopForm | None:
        """The static force as affine column blocks for the closed loop (:class:`LoopForm`), or
        ``None`` when it has none (static nonlinear parameters inside the columns).

        The default is the design columns as one block; the loop checks they are affine in the
        states and uses its generic per-step path when they are not. A model whose force is a
        blend of affine forces (``two-mode``) says so here.
        """
        if self.n_static_nonlinear:
            return None
        return LoopForm(self._columns, self._column_roles(),
                        (np.arange(len(self._linear_parameters())),))

    # -- what the fit and the report need to know ----------------------------------------
    EXAMPLE_OPTIONS: ClassVar[tuple[dict[str, Any], ...]] = ({},)
    """Option sets (besides the F_zh ones) that exercise the model's distinct code paths; the
    tests run every catalogue model with each."""

    def conditioning_hints(self) -> tuple[tuple[tuple[str, ...], str], ...]:
        """``((names, why), ...)``: the likely cause of an ill-conditioned fit whose weakest
        direction involves any of ``names``; the first that matches is shown."""
        return ()

    def identified_combinations(self) -> tuple[IdentifiedCombination, ...]:
        """What the data determine when a pair of this model's parameters is not separately
        identified (e.g. the acceleration and offset terms when F_zh is quasi-static)."""
        return ()

    def derived_quantities(self) -> tuple[DerivedQuantity, ...]:
        """Functions of the parameters every fit reports beside them (e.g. the lag's natural
        frequency when its parameters are its delay and damping ratio)."""
        return ()

    def nests(self) -> tuple[Nesting, ...]:
        """The simpler models this one contains and at which parameter values (the lag at zero
        delay, two coefficient sets made equal). The fit evaluates each nested model's optimum
        in this model's space, seeds the swarm with it, and never ends above it."""
        return ()

    def _fz_options(self) -> dict[str, Any]:
        """The F_zh options of this instance, to build a nested model with the same F_zh."""
        opts: dict[str, Any] = {"fz_source": self.fz_source}
        if self.uses_load_transfer:
            opts.update(vehicle=self.vehicle, trailer_tare_kg=self.trailer_tare_kg,
                        grade_deg=self.grade_deg)
        return opts

    def naive_static(self, p: Mapping[str, float], signals: Mapping[str, np.ndarray],
                     fz_N: np.ndarray) -> np.ndarray:
        """Plain reference of the static prediction of one particle, ``(n_samples,)``, for
        :mod:`model.hitch_naive`.

        ``p``: parameter name -> value; ``signals``: role -> SI array (the roles of
        :meth:`_column_roles`); ``fz_N``: the F_zh of the particle. Models write their terms out
        one by one here, independently of :meth:`_columns`; this default, for models that do
        not, is the design columns times the coefficients.
        """
        lin = np.array([p[q.name] for q in self.parameters if q.linear])
        if self.n_static_nonlinear:
            theta_s = np.array([[p[q.name] for q in self._static_nonlinear_parameters()]])
            fz = np.asarray(fz_N, dtype=np.float64)[None, :]
            return self._nonlinear_columns(signals, fz, theta_s)[0] @ lin
        return self._columns(signals, fz_N) @ lin

    def naive_output(self, u: np.ndarray, p: Mapping[str, float], dt_s: float) -> np.ndarray:
        """Plain reference of the model's output dynamics applied to the static prediction
        ``u`` of one particle (identity for a static model)."""
        if self.n_dynamic:
            raise NotImplementedError(f"model {self.name!r} has output dynamics but no plain "
                                      "reference of them (naive_output)")
        return u

    # -- parameters ------------------------------------------------------------------------
    @property
    def param_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters)

    @property
    def param_units(self) -> tuple[str, ...]:
        return tuple(p.unit for p in self.parameters)

    @property
    def n_params(self) -> int:
        return len(self.parameters)

    @property
    def linear_index(self) -> np.ndarray:
        """Positions (in ``param_names``) of the linear parameters."""
        return np.array([i for i, p in enumerate(self.parameters) if p.linear], dtype=int)

    @property
    def nonlinear_index(self) -> np.ndarray:
        """Positions (in ``param_names``) of the nonlinear parameters."""
        return np.array([i for i, p in enumerate(self.parameters) if not p.linear], dtype=int)

    @property
    def is_linear(self) -> bool:
        """True when every parameter enters linearly (least squares is the exact optimum)."""
        return all(p.linear for p in self.parameters)

    @property
    def uses_load_transfer(self) -> bool:
        return self.fz_source == "load-transfer"

    @property
    def n_dynamic(self) -> int:
        return len(self._dynamic_parameters())

    @property
    def n_static_nonlinear(self) -> int:
        return len(self._static_nonlinear_parameters())

    def options(self) -> dict[str, Any]:
        """The options this instance was built with, JSON-safe: ``get_model(name, **options())``
        rebuilds it."""
        opts: dict[str, Any] = {"fz_source": self.fz_source}
        if self.uses_load_transfer:
            opts["vehicle"] = dataclasses.asdict(self.vehicle)
            opts["trailer_tare_kg"] = self.trailer_tare_kg
            opts["grade_deg"] = self.grade_deg
        opts.update(self._option_dict())
        return opts

    def __repr__(self) -> str:
        opts = ", ".join(f"{k}={v!r}" for k, v in self.options().items() if k != "vehicle")
        return f"{type(self).__name__}({opts})"

    # -- inputs ----------------------------------------------------------------------------
    def required_roles(self) -> tuple[str, ...]:
        """Run roles the model reads (besides ``hitch_fx``, the target)."""
        roles = list(self._column_roles())
        extra = "accel" if self.uses_load_transfer else "hitch_fz"
        if extra not in roles:
            roles.append(extra)
        return tuple(roles)

    def prepare(self, run: Run) -> RunInputs:
        """Read and check what the model needs from ``run``, once.

        Raises
        ------
        RunFormatError
            A channel the model needs is missing (named), or the load-transfer F_zh is asked for
            a run without a payload.
        """
        run.require(*self.required_roles())
        signals = {role: run.signal(role) for role in self._column_roles()}
        n = run.n_samples
        if self.n_static_nonlinear:
            return self._prepare_static_nonlinear(run, signals)
        if not self.uses_load_transfer:
            fz = run.signal("hitch_fz")
            return RunInputs(run.name, n, run.dt_s, self._columns(signals, fz), None, fz,
                             {"fz_source": self.fz_source})
        fz0, dfz_dk2, k2, meta = self._load_transfer_terms(run)
        design0 = self._columns(signals, fz0)
        design_k2 = self._columns(signals, dfz_dk2) - self._columns(signals, np.zeros(n))
        return RunInputs(run.name, n, run.dt_s, design0, design_k2, fz0 + k2 * dfz_dk2, meta)

    def _prepare_static_nonlinear(self, run: Run, signals: dict[str, np.ndarray]) -> RunInputs:
        n, k = run.n_samples, len(self._linear_parameters())
        undefined = np.full((n, k), np.nan)
        if not self.uses_load_transfer:
            fz = run.signal("hitch_fz")
            return RunInputs(run.name, n, run.dt_s, undefined, None, fz,
                             {"fz_source": self.fz_source}, signals=signals, fz_terms=(fz, None))
        fz0, dfz_dk2, k2, meta = self._load_transfer_terms(run)
        return RunInputs(run.name, n, run.dt_s, undefined, None, fz0 + k2 * dfz_dk2, meta,
                         signals=signals, fz_terms=(fz0, dfz_dk2))

    def _load_transfer_terms(self, run: Run) -> tuple[np.ndarray, np.ndarray, float, dict[str, Any]]:
        """The load-transfer F_zh of ``run`` as ``fz0 + K2 dfz_dk2``: ``(fz0, dfz_dk2, the
        vehicle's own K2, metadata)``."""
        if run.payload_kg is None:
            raise RunFormatError(
                "the load-transfer F_zh needs the semitrailer mass (tare + payload) but the run "
                "has no payload: give payload_kg or name the run BRmmsss",
                source=run.raw.source,
            )
        vehicle = self.vehicle.with_semitrailer_mass(
            semitrailer_mass_kg(run.payload_kg, self.trailer_tare_kg))
        if run.trailer_accel_mps2 is not None:
            a_x2, a_source = run.trailer_accel_mps2, "trailer_accel"
        else:
            a_x2, a_source = run.signal("accel"), "accel"
        grade = math.radians(self.grade_deg)
        fz0 = np.full(run.n_samples, float(static_hitch_fz_N(vehicle, grade)))
        dfz_dk2 = -load_transfer_N(vehicle, a_x2, K2=1.0)
        meta = {"fz_source": self.fz_source, "semitrailer_mass_kg": vehicle.m2_kg,
                "a_x2_source": a_source, "static_hitch_fz_N": float(fz0[0])}
        return fz0, dfz_dk2, vehicle.K2, meta

    # -- evaluation ------------------------------------------------------------------------
    def split_nonlinear(self, theta_nl) -> tuple[np.ndarray, np.ndarray | None]:
        """Nonlinear values ``(P, n_nonlinear)`` split into the ``(P, n_dynamic)`` parameters of
        the model's own dynamics (``tau``, ``zeta``) and ``(P,)`` K2 (``None`` without)."""
        nl = np.atleast_2d(np.asarray(theta_nl, dtype=np.float64))
        n_nl = self.nonlinear_index.size
        if nl.shape[1] != n_nl:
            raise ValueError(f"model {self.name!r} has {n_nl} nonlinear parameter(s) "
                             f"{[self.param_names[i] for i in self.nonlinear_index]}, "
                             f"got theta_nl of shape {nl.shape}")
        k2 = nl[:, -1] if self.uses_load_transfer else None
        return nl[:, : self.n_dynamic], k2

    def _static_nonlinear_design(self, inp: RunInputs, theta_nl: np.ndarray, kernel) -> np.ndarray:
        """Design ``(P, n, k)`` of a model with static nonlinear parameters: its columns per
        particle, through the output dynamics when it has any."""
        if inp.signals is None or inp.fz_terms is None:
            raise ValueError(f"run {inp.name!r} was not prepared by model {self.name!r}")
        nl = np.atleast_2d(np.asarray(theta_nl, dtype=np.float64))
        theta_dyn, k2 = self.split_nonlinear(nl)
        theta_s = nl[:, self.n_dynamic: self.n_dynamic + self.n_static_nonlinear]
        fz0, dfz = inp.fz_terms
        fz = (np.broadcast_to(fz0, (nl.shape[0], inp.n_samples)) if k2 is None
              else fz0[None, :] + k2[:, None] * dfz[None, :])
        X = self._nonlinear_columns(inp.signals, fz, theta_s)
        kern = self._kernel_for(inp, theta_dyn, kernel)
        if kern is None:
            return X
        out = apply_response(X, kern.step)
        ident = np.broadcast_to(kern.identity, (out.shape[0],))
        if ident.any():
            out[ident] = np.broadcast_to(X, out.shape)[ident]
        return out

    def _kernel_for(self, inp: RunInputs, theta_dyn: np.ndarray, kernel) -> StepKernel | None:
        if self.n_dynamic == 0:
            return None
        if inp.metadata.get("windowed"):
            raise ValueError(f"model {self.name!r} has output dynamics: evaluate it on the whole "
                             f"run {inp.name!r}, then window the prediction")
        if kernel is None:
            kernel = self.response_kernel(theta_dyn, inp.dt_s, inp.n_samples)
        if not isinstance(kernel, StepKernel):
            kernel = StepKernel(kernel)
        if kernel.n_max < inp.n_samples:
            raise ValueError(f"run {inp.name!r}: a response kernel of {kernel.n_max} samples is "
                             f"shorter than the run ({inp.n_samples})")
        return kernel

    def design_inputs(self, inp: RunInputs, theta_nl=None, *, kernel=None) -> np.ndarray:
        """:meth:`design` on prepared inputs.

        ``kernel``: a precomputed :class:`StepKernel` (or step-response array) of
        :meth:`response_kernel` for this swarm, at least ``n_samples`` long.
        """
        if self.is_linear:
            return inp.design0
        if theta_nl is None:
            raise ValueError(f"model {self.name!r} is nonlinear: design needs theta_nl "
                             f"({[self.param_names[i] for i in self.nonlinear_index]})")
        if self.n_static_nonlinear:
            return self._static_nonlinear_design(inp, theta_nl, kernel)
        theta_dyn, k2 = self.split_nonlinear(theta_nl)
        P = theta_dyn.shape[0]
        kern = self._kernel_for(inp, theta_dyn, kernel)
        if kern is None:
            if k2 is not None:
                return inp.design0 + k2[:, None, None] * inp.design_k2
            return np.array(np.broadcast_to(inp.design0, (P, *inp.design0.shape)))
        # lagged columns: first row + (column increments) * (step kernel), per particle
        f0, f1 = inp.delta_spectra(kern.nfft)
        row0 = np.broadcast_to(inp.design0[0], (P, f0.shape[0]))
        if k2 is not None:
            fx = f0[None] + k2[:, None, None] * f1[None]
            row0 = row0 + k2[:, None] * inp.design_k2[0][None]
        else:
            fx = f0[None]
        lagged = scipy.fft.irfft(fx * kern.spectrum[:, None, :], kern.nfft, axis=2)
        out = np.ascontiguousarray(lagged[:, :, : inp.n_samples].transpose(0, 2, 1))
        out += row0[:, None, :]
        ident = np.broadcast_to(kern.identity, (P,))
        if ident.any():
            static = (inp.design0[None] if k2 is None
                      else inp.design0 + k2[ident][:, None, None] * inp.design_k2)
            out[ident] = static
        return out

    def predict_inputs(self, theta, inp: RunInputs, *, kernel=None) -> np.ndarray:
        """:meth:`predict` on prepared inputs (``kernel`` as in :meth:`design_inputs`)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        if theta.shape[1] != self.n_params:
            raise ValueError(f"model {self.name!r} has {self.n_params} parameters "
                             f"{list(self.param_names)}, got theta of shape {theta.shape}")
        lin = theta[:, self.linear_index]
        if self.is_linear:
            return lin @ inp.design0.T
        if self.n_static_nonlinear:
            X = self._static_nonlinear_design(inp, theta[:, self.nonlinear_index], kernel)
            return np.einsum("pnk,pk->pn", X, lin)
        theta_dyn, k2 = self.split_nonlinear(theta[:, self.nonlinear_index])
        kern = self._kernel_for(inp, theta_dyn, kernel)
        if kern is None:
            u = lin @ inp.design0.T
            if k2 is not None:
                u += k2[:, None] * (lin @ inp.design_k2.T)
            return u
        # The lag is linear: transform the particle-independent column increments once per run
        # and combine them per particle in the frequency domain; one inverse FFT per particle.
        f0, f1 = inp.delta_spectra(kern.nfft)
        spec = lin @ f0
        u0 = lin @ inp.design0[0]
        if k2 is not None:
            spec += k2[:, None] * (lin @ f1)
            u0 += k2 * (lin @ inp.design_k2[0])
        spec *= kern.spectrum
        y = scipy.fft.irfft(spec, kern.nfft, axis=1)[:, : inp.n_samples]
        y += u0[:, None]
        ident = np.broadcast_to(kern.identity, (lin.shape[0],))
        if ident.any():
            u = lin[ident] @ inp.design0.T
            if k2 is not None:
                u += k2[ident][:, None] * (lin[ident] @ inp.design_k2.T)
            y[ident] = u
        return y

    def design(self, run: Run, theta_nl: np.ndarray | None = None) -> np.ndarray:
        """Design matrix of the linear parameters.

        Parameters
        ----------
        run
            The run.
        theta_nl
            ``(n_particles, n_nonlinear)`` values of the nonlinear parameters, or ``None`` for a
            linear model.

        Returns
        -------
        numpy.ndarray
            ``(n_samples, n_linear)`` for a linear model; ``(n_particles, n_samples, n_linear)``
            when the model is nonlinear (for ``lagged``, the lagged columns).
        """
        return self.design_inputs(self.prepare(run), theta_nl)

    def predict(self, theta: np.ndarray, run: Run) -> np.ndarray:
        """Predicted F_xh (N), ``(n_particles, n_samples)`` for ``theta`` ``(n_particles, n_params)``."""
        return self.predict_inputs(theta, self.prepare(run))

    # -- bounds ----------------------------------------------------------------------------
    def default_bounds(self, runs: Sequence[Run]) -> tuple[np.ndarray, np.ndarray]:
        """Sign-free search bounds scaled from the data.

        For each linear coefficient the bound is the value that alone would explain ten times the
        RMS hitch force with the RMS of its regressor: ``10 rms(F_xh) / rms(x_j)``, symmetric about
        zero (the regressors evaluated at the middle of the nonlinear bounds). Nonlinear
        parameters get :meth:`nonlinear_bounds`.
        """
        runs = list(runs)
        y = np.concatenate([r.signal("hitch_fx") for r in runs])
        nl = self.nonlinear_index
        theta_nl = None
        if nl.size:
            lo_nl, hi_nl = self.nonlinear_bounds(runs)
            theta_nl = (0.5 * (lo_nl + hi_nl))[None, :]
        cols = []
        for r in runs:
            X = self.design(r, theta_nl)
            cols.append(X[0] if X.ndim == 3 else X)
        X = np.concatenate(cols, axis=0)
        y_rms = float(np.sqrt(np.mean(y**2))) or 1.0
        x_rms = np.sqrt(np.mean(X**2, axis=0))
        half = np.where(x_rms > 0, 10.0 * y_rms / np.where(x_rms > 0, x_rms, 1.0), 10.0 * y_rms)
        lo = np.empty(self.n_params)
        hi = np.empty(self.n_params)
        lo[self.linear_index], hi[self.linear_index] = -half, half
        if nl.size:
            lo[nl], hi[nl] = lo_nl, hi_nl
        return lo, hi

    def nonlinear_bounds(self, runs: Sequence[Run]) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of the nonlinear parameters, in the order of :attr:`nonlinear_index`."""
        lo, hi = self._dynamic_bounds(list(runs))
        if self.n_static_nonlinear:
            lo_s, hi_s = self._static_nonlinear_bounds(list(runs))
            lo, hi = np.append(lo, lo_s), np.append(hi, hi_s)
        if self.uses_load_transfer:
            lo = np.append(lo, K2_BOUNDS[0])
            hi = np.append(hi, K2_BOUNDS[1])
        return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)

