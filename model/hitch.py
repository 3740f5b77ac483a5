"""Hitch-force models: the catalogue the service fits.

A model maps a run's recorded inputs (speed, acceleration, displacement, vertical hitch force,
brake signal) and a coefficient vector to the predicted longitudinal hitch force F_xh (N), for a
whole swarm of coefficient vectors at once.

Catalogue
---------
``velocity``
    Thesis Eq. 5, the default: ``F_xh = -A21 v - A22 a + A23 x - B24 F_zh - C25 S_br - O_ff``.
``legacy``
    The same without the velocity term (the model the thesis improved on).
``two-mode``
    A braking and a towing coefficient set of the velocity form, blended by a logistic of the
    tractor acceleration of fixed width (option ``blend_width_mps2``), so the model stays linear.
``lagged``
    The velocity model (option ``base``: any of the above) followed by a second-order response lag
    with natural frequency ``wn`` (rad/s) and damping ratio ``zeta``: nonlinear in those two.
    First-order-hold discretisation, so it becomes its base model as ``wn -> inf``.

Every model takes ``fz_source="measured"`` (TruckSim ``Fz_H``) or ``"load-transfer"`` (thesis
Eq. 1-2, see :mod:`model.load_transfer`, with the semitrailer mass tare + the run's payload and a
nonlinear parameter ``K2``).

Conventions
-----------
``theta`` is always ``(n_particles, n_params)`` in the order of :attr:`HitchModel.param_names`:
the linear coefficients first, then the model's own nonlinear parameters (``wn``, ``zeta``), then
``K2``. Predictions are ``(n_particles, n_samples)``. For fixed nonlinear parameters the prediction
is linear in the rest, and :meth:`HitchModel.design` gives the design matrix so that
``predict(theta) == design(theta_nl) @ theta_lin``; optimisers use that for sufficient
statistics, least-squares oracles and separable fits.

Adding a model
--------------
Write one subclass of :class:`HitchModel` that sets :attr:`~HitchModel.name` and
:attr:`~HitchModel.description` and implements :meth:`~HitchModel._linear_parameters`,
:meth:`~HitchModel._column_roles` and :meth:`~HitchModel._columns` (the design columns, affine in
F_zh); register it with :func:`register`. The F_zh source, K2, swarm evaluation and bounds come
from the base class. A model with its own dynamics also overrides
:meth:`~HitchModel._dynamic_parameters`, :meth:`~HitchModel.response_kernel` and
:meth:`~HitchModel._dynamic_bounds`.
"""

from __future__ import annotations

import dataclasses
import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.fft
from scipy.special import expit

from model.errors import RunFormatError
from model.load_transfer import load_transfer_N, static_hitch_fz_N
from model.run import Run
from model.vehicle import DEFAULT_TRAILER_TARE_KG, TABLE1, VehicleParams, semitrailer_mass_kg

__all__ = [
    "FZ_SOURCES",
    "MODELS",
    "HitchModel",
    "LaggedModel",
    "LegacyModel",
    "Parameter",
    "RunInputs",
    "StepKernel",
    "TwoModeModel",
    "VelocityModel",
    "apply_response",
    "get_model",
    "register",
    "second_order_foh_kernel",
    "second_order_step_response",
]

FZ_SOURCES = ("measured", "load-transfer")
"""Where a model takes the vertical hitch force F_zh from."""

K2_BOUNDS = (0.0, 3.0)
"""Search range of K2: 0 is no load transfer, 1 the rigid-body value; up to 3 lets it absorb the
trailer-brake moment term the thesis drops (DOMAIN.md section 2) and pitch dynamics."""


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
    """

    name: str
    unit: str
    description: str
    linear: bool = True


@dataclass(frozen=True, eq=False)
class RunInputs:
    """What a model reads from one run, precomputed once for many swarm evaluations.

    The design matrix is affine in K2: ``design(K2) = design0 + K2 * design_k2``.

    Attributes
    ----------
    name
        The run's name, for messages.
    n_samples
        Samples in the run.
    dt_s
        Sample interval (s), used by response lags.
    design0
        ``(n_samples, n_linear)``: the design with measured F_zh, or with K2 = 0 for the
        load-transfer F_zh.
    design_k2
        ``(n_samples, n_linear)`` derivative of the design by K2 (load-transfer only), else ``None``.
    hitch_fz_N
        F_zh the model uses: measured, or the load-transfer F_zh at the vehicle's own K2.
    metadata
        ``fz_source``; for the load-transfer F_zh also ``semitrailer_mass_kg``, ``a_x2_source``
        (``"trailer_accel"`` or ``"accel"``) and ``static_hitch_fz_N``.
    """

    name: str
    n_samples: int
    dt_s: float
    design0: np.ndarray
    design_k2: np.ndarray | None
    hitch_fz_N: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)
    _spectra: dict[int, tuple[np.ndarray, np.ndarray | None]] = field(
        default_factory=dict, repr=False)

    def windowed(self, mask: np.ndarray | slice) -> RunInputs:
        """The inputs restricted to the samples of ``mask`` (boolean or slice), for models without
        dynamics only (a lag needs the whole history; :meth:`HitchModel.predict_inputs` refuses
        these)."""
        design0 = self.design0[mask]
        return dataclasses.replace(
            self, n_samples=int(design0.shape[0]), design0=design0,
            design_k2=None if self.design_k2 is None else self.design_k2[mask],
            hitch_fz_N=self.hitch_fz_N[mask], metadata={**self.metadata, "windowed": True},
            _spectra={},
        )

    def delta_spectra(self, nfft: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Real FFTs (length ``nfft``) of the sample-to-sample increments of the design columns,
        ``(n_linear, nfft // 2 + 1)`` each for ``design0`` and ``design_k2``; cached per ``nfft``.

        A lag's output is ``row 0 + increments * step kernel``; the increments do not depend
        on the particle, so their spectra are computed once per run.
        """
        cached = self._spectra.get(nfft)
        if cached is None:
            def spec(X):
                dX = np.diff(X, axis=0, prepend=X[:1])
                return np.ascontiguousarray(scipy.fft.rfft(dX, nfft, axis=0).T)
            cached = (spec(self.design0),
                      None if self.design_k2 is None else spec(self.design_k2))
            self._spectra[nfft] = cached
        return cached


class StepKernel:
    """Step kernels ``(P, n_max)`` of a swarm's output dynamics (see :func:`apply_response`).

    For the lag, the first-order-hold kernel :func:`second_order_foh_kernel`. One kernel serves
    every run of its sample interval that is at most ``n_max`` long: the FFT length
    ``nfft >= 2 n_max - 1`` keeps the linear convolution free of wrap-around, and the kernel's
    spectrum is computed once.
    """

    def __init__(self, step_response: np.ndarray) -> None:
        self.step = np.atleast_2d(np.asarray(step_response, dtype=np.float64))
        self.n_max = int(self.step.shape[1])
        self.nfft = scipy.fft.next_fast_len(2 * self.n_max - 1, real=True)
        self._spectrum: np.ndarray | None = None

    @property
    def spectrum(self) -> np.ndarray:
        """``(P, nfft // 2 + 1)`` real FFT of the step kernels."""
        if self._spectrum is None:
            self._spectrum = scipy.fft.rfft(self.step, self.nfft, axis=1)
        return self._spectrum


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
            *self._linear_parameters(), *self._dynamic_parameters(), *k2)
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

    @abstractmethod
    def _columns(self, signals: Mapping[str, np.ndarray], fz_N: np.ndarray) -> np.ndarray:
        """Design columns ``(n_samples, n_linear)`` from the role signals and an F_zh ``(n,)``.

        Must be affine in ``fz_N``: the base class derives the K2 dependence from two calls.
        """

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
        if not self.uses_load_transfer:
            fz = run.signal("hitch_fz")
            return RunInputs(run.name, n, run.dt_s, self._columns(signals, fz), None, fz,
                             {"fz_source": self.fz_source})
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
        fz0 = np.full(n, float(static_hitch_fz_N(vehicle, grade)))
        dfz_dk2 = -load_transfer_N(vehicle, a_x2, K2=1.0)
        design0 = self._columns(signals, fz0)
        design_k2 = self._columns(signals, dfz_dk2) - self._columns(signals, np.zeros(n))
        return RunInputs(
            run.name, n, run.dt_s, design0, design_k2, fz0 + vehicle.K2 * dfz_dk2,
            {"fz_source": self.fz_source, "semitrailer_mass_kg": vehicle.m2_kg,
             "a_x2_source": a_source, "static_hitch_fz_N": float(fz0[0])},
        )

    # -- evaluation ------------------------------------------------------------------------
    def split_nonlinear(self, theta_nl) -> tuple[np.ndarray, np.ndarray | None]:
        """Nonlinear values ``(P, n_nonlinear)`` split into the ``(P, n_dynamic)`` parameters of
        the model's own dynamics (``wn``, ``zeta``) and ``(P,)`` K2 (``None`` without)."""
        nl = np.atleast_2d(np.asarray(theta_nl, dtype=np.float64))
        n_nl = self.nonlinear_index.size
        if nl.shape[1] != n_nl:
            raise ValueError(f"model {self.name!r} has {n_nl} nonlinear parameter(s) "
                             f"{[self.param_names[i] for i in self.nonlinear_index]}, "
                             f"got theta_nl of shape {nl.shape}")
        k2 = nl[:, -1] if self.uses_load_transfer else None
        return nl[:, : self.n_dynamic], k2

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
        if self.uses_load_transfer:
            lo = np.append(lo, K2_BOUNDS[0])
            hi = np.append(hi, K2_BOUNDS[1])
        return np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)


# -- the thesis's linear models ------------------------------------------------------------

_VELOCITY_PARAMS = (
    Parameter("A21", "N s/m", "velocity coefficient (-A21 v)"),
    Parameter("A22", "kg", "acceleration coefficient (-A22 a), of the order of the semitrailer mass"),
    Parameter("A23", "N/m", "displacement coefficient (+A23 x)"),
    Parameter("B24", "1", "vertical hitch force coefficient (-B24 F_zh)"),
    Parameter("C25", "N/MPa", "brake signal coefficient (-C25 S_br)"),
    Parameter("O_ff", "N", "offset (-O_ff)"),
)

_VELOCITY_ROLES = ("speed", "accel", "displacement", "brake")


def _velocity_columns(signals: Mapping[str, np.ndarray], fz_N: np.ndarray) -> np.ndarray:
    """Columns of thesis Eq. 5 with their signs: [-v, -a, +x, -F_zh, -S_br, -1]."""
    v = signals["speed"]
    return np.column_stack([
        -v,
        -signals["accel"],
        signals["displacement"],
        -fz_N,
        -signals["brake"],
        -np.ones_like(v),
    ])


class VelocityModel(HitchModel):
    """Thesis Eq. 5: F_xh = -A21 v - A22 a + A23 x - B24 F_zh - C25 S_br - O_ff."""

    name = "velocity"
    description = "thesis Eq. 5, the new braking hitch model with a velocity term"

    def _linear_parameters(self) -> tuple[Parameter, ...]:
        return _VELOCITY_PARAMS

    def _column_roles(self) -> tuple[str, ...]:
        return _VELOCITY_ROLES

    def _columns(self, signals, fz_N):
        return _velocity_columns(signals, fz_N)


class LegacyModel(HitchModel):
    """The model the thesis improved on: Eq. 5 without the velocity term."""

    name = "legacy"
    description = "thesis Eq. 5 without the velocity term (the old model)"

    def _linear_parameters(self) -> tuple[Parameter, ...]:
        return _VELOCITY_PARAMS[1:]

    def _column_roles(self) -> tuple[str, ...]:
        return ("accel", "displacement", "brake")

    def _columns(self, signals, fz_N):
        a = signals["accel"]
        return np.column_stack([-a, signals["displacement"], -fz_N, -signals["brake"],
                                -np.ones_like(a)])


def braking_weight(accel_mps2, blend_width_mps2: float) -> np.ndarray:
    """Weight of the braking set, ``1 / (1 + exp(a / width))``: 1 in hard braking, 1/2 at a = 0."""
    return expit(-np.asarray(accel_mps2, dtype=np.float64) / blend_width_mps2)


class TwoModeModel(HitchModel):
    """Separate braking and towing sets of the velocity form, blended by the tractor acceleration.

    ``F_xh = w_b(a) F_velocity(theta_brake) + (1 - w_b(a)) F_velocity(theta_tow)`` with
    ``w_b(a) = 1 / (1 + exp(a / blend_width_mps2))``. The width is an option, not a parameter, so
    the model is linear in all twelve coefficients; a smooth blend avoids chattering near a = 0.

    Parameters
    ----------
    blend_width_mps2
        Logistic width (m/s^2); the weight goes from 0.27 to 0.73 over +-1 width.
    **options
        F_zh options of :class:`HitchModel`.
    """

    name = "two-mode"
    description = ("braking and towing coefficient sets of thesis Eq. 5, blended by a logistic "
                   "of the tractor acceleration")
    DEFAULT_BLEND_WIDTH_MPS2 = 0.2

    def __init__(self, *, blend_width_mps2: float = DEFAULT_BLEND_WIDTH_MPS2, **options) -> None:
        width = float(blend_width_mps2)
        if not (width > 0 and math.isfinite(width)):
            raise ValueError(f"blend_width_mps2 must be a positive number, not {blend_width_mps2!r}")
        self.blend_width_mps2 = width
        super().__init__(**options)

    def _linear_parameters(self) -> tuple[Parameter, ...]:
        out = []
        for mode, what in (("brake", "braking"), ("tow", "towing")):
            out += [Parameter(f"{p.name}_{mode}", p.unit, f"{what} set: {p.description}")
                    for p in _VELOCITY_PARAMS]
        return tuple(out)

    def _column_roles(self) -> tuple[str, ...]:
        return _VELOCITY_ROLES

    def _columns(self, signals, fz_N):
        X = _velocity_columns(signals, fz_N)
        w = braking_weight(signals["accel"], self.blend_width_mps2)[:, None]
        return np.concatenate([w * X, (1.0 - w) * X], axis=1)

    def _option_dict(self) -> dict[str, Any]:
        return {"blend_width_mps2": self.blend_width_mps2}


# -- the response lag ----------------------------------------------------------------------

def _expm1_over_x(x: np.ndarray) -> np.ndarray:
    safe = np.where(x == 0.0, 1.0, x)
    return np.where(x == 0.0, 1.0, np.expm1(safe) / safe)


def _check_lag(wn_radps, zeta) -> tuple[np.ndarray, np.ndarray]:
    wn = np.asarray(wn_radps, dtype=np.float64).reshape(-1, 1)
    z = np.asarray(zeta, dtype=np.float64).reshape(-1, 1)
    if not (np.all(np.isfinite(wn)) and np.all(wn > 0)):
        raise ValueError(f"lag natural frequency wn must be finite and > 0 rad/s, got {wn.ravel()}")
    if not (np.all(np.isfinite(z)) and np.all(z >= 0)):
        raise ValueError(f"lag damping ratio zeta must be finite and >= 0, got {z.ravel()}")
    if wn.shape[0] != z.shape[0]:
        raise ValueError(f"wn and zeta must be the same length, got {wn.shape[0]} and {z.shape[0]}")
    return wn, z


def _second_order_modes(wn: np.ndarray, z: np.ndarray, t: np.ndarray):
    """The free response of ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` as two functions of ``t``.

    ``c = e^{-zeta wn t} cos(wd t)``, ``s = e^{-zeta wn t} sin(wd t) / wd`` (underdamped) or with
    cosh/sinh and ``r = wn sqrt(zeta^2 - 1)`` (overdamped), ``s -> t e^{-wn t}`` at critical
    damping. Written so that nothing overflows or cancels badly: ``sin(wd t) / wd`` stays accurate
    as ``zeta -> 1``, the two decaying exponentials use the stable slow rate
    ``wn / (zeta + sqrt(zeta^2 - 1))`` and ``expm1`` where they nearly coincide. Both satisfy
    ``c' = -zeta wn c + wn^2 (zeta^2 - 1) s`` and ``s' = c - zeta wn s``.

    ``wn``, ``z`` are ``(P, 1)``, ``t`` ``(1, m)``; returns two ``(P, m)`` arrays.
    """
    c = np.empty((wn.shape[0], t.shape[1]))
    s = np.empty_like(c)
    q = (z - 1.0) * (z + 1.0)
    root = np.sqrt(np.abs(q))
    under = (q < 0).ravel()
    if under.any():
        w, zu = wn[under], z[under]
        wd = w * root[under]
        decay = np.exp(-zu * w * t)
        angle = wd * t
        c[under] = decay * np.cos(angle)
        # sin(wd t) / wd, not zeta / sqrt(1 - zeta^2): no blow-up as zeta -> 1 (wd -> 0)
        s[under] = decay * np.where(wd > 0, np.sin(angle) / np.where(wd > 0, wd, 1.0), t)
    over = ~under
    if over.any():
        w, zo, ro = wn[over], z[over], root[over]
        slow_rate = w / (zo + ro)          # = zeta wn - r, without the cancellation
        fast_rate = w * (zo + ro)          # = zeta wn + r
        rb = 0.5 * (fast_rate - slow_rate)
        fast = np.exp(-fast_rate * t)
        slow = np.exp(-slow_rate * t)
        c[over] = 0.5 * (slow + fast)
        rt = rb * t
        near = rt < 0.5
        s_near = fast * t * _expm1_over_x(2.0 * np.where(near, rt, 0.0))
        s_far = (slow - fast) / (2.0 * np.where(rb > 0, rb, 1.0))
        s[over] = np.where(near, s_near, s_far)
    return c, s


def second_order_step_response(wn_radps, zeta, dt_s: float, n: int) -> np.ndarray:
    """Continuous unit step response of ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` at ``t = k dt``.

    ``S(t) = 1 - e^{-zeta wn t} [cos(wd t) + zeta wn sin(wd t) / wd]`` (and its overdamped and
    critical forms, see :func:`_second_order_modes`), ``(P, n)``, ``S[0] = 0``. This is the
    zero-order-hold step kernel; the lag itself uses :func:`second_order_foh_kernel`.

    Parameters
    ----------
    wn_radps, zeta
        ``(P,)`` natural frequencies (rad/s, > 0) and damping ratios (>= 0).
    dt_s
        Sample interval (s).
    n
        Number of samples.
    """
    wn, z = _check_lag(wn_radps, zeta)
    t = np.arange(n, dtype=np.float64)[None, :] * float(dt_s)
    c, s = _second_order_modes(wn, z, t)
    return 1.0 - c - (z * wn) * s


def second_order_foh_kernel(wn_radps, zeta, dt_s: float, n: int) -> np.ndarray:
    """First-order-hold (triangle-hold) step kernel of ``wn^2 / (s^2 + 2 zeta wn s + wn^2)``.

    ``K[j]`` is the output at ``t_j`` when the input rises linearly from 0 at ``t_{-1}`` to 1 at
    ``t_0`` and stays there: the mean of the continuous step response ``S`` over
    ``[t_j, t_{j+1}]``. With it, :func:`apply_response` is exact for inputs that are linear
    between samples. In closed form, with the error ``e = 1 - S`` and its antiderivative
    ``E = (e' + 2 zeta wn e) / wn^2 = (2 zeta / wn) c + (2 zeta^2 - 1) s`` (``E' = -e`` follows
    from the ODE; ``c``, ``s`` from :func:`_second_order_modes`)::

        K[j] = 1 - (E(t_j) - E(t_{j+1})) / dt

    Properties: ``K[0]``, the mean of ``S`` over the first interval, is the direct feedthrough
    (``1 - 2 zeta / (wn dt)`` for a fast lag), so ``K -> 1`` and the lag vanishes as
    ``wn -> inf``; ``K[j] -> 1`` (unit DC gain) for a damped lag; the poles are the exact
    ``e^{p dt}``.

    Parameters
    ----------
    wn_radps, zeta
        ``(P,)`` natural frequencies (rad/s, > 0) and damping ratios (>= 0).
    dt_s
        Sample interval (s).
    n
        Number of samples.

    Returns
    -------
    numpy.ndarray
        ``(P, n)``.
    """
    wn, z = _check_lag(wn_radps, zeta)
    dt = float(dt_s)
    t = np.arange(n + 1, dtype=np.float64)[None, :] * dt
    c, s = _second_order_modes(wn, z, t)
    E = (2.0 * z / wn) * c + (2.0 * z * z - 1.0) * s
    return 1.0 - (E[:, :-1] - E[:, 1:]) / dt


def apply_response(u: np.ndarray, step_kernel: np.ndarray) -> np.ndarray:
    """Pass ``u`` through the linear system whose hold step kernel is ``step_kernel``.

    The system starts at rest in steady state with the first sample (``y[0] = u[0]``); each
    input increment ``du[i] = u[i] - u[i-1]`` contributes ``du[i] K[k - i]`` to ``y[k]``:
    ``y[k] = u[0] + sum_{i<=k} du[i] K[k - i]``, one FFT convolution per particle along the
    sample axis. ``K`` fixes the hold: :func:`second_order_foh_kernel` (the lag's, input linear
    between samples, ``K[0]`` the direct feedthrough) or :func:`second_order_step_response`
    (zero-order hold, ``K[0] = 0``: one sample of delay).

    Parameters
    ----------
    u
        ``(P, n)`` or ``(P, n, k)`` (broadcastable: a leading 1 is fine) signals, samples on axis 1.
    step_kernel
        ``(P, n)`` step kernels.
    """
    u = np.asarray(u, dtype=np.float64)
    n = u.shape[1]
    K = step_kernel[:, :n]
    if u.ndim == 3:
        K = K[:, :, None]
    du = np.diff(u, axis=1, prepend=u[:, :1])
    nfft = scipy.fft.next_fast_len(2 * n - 1, real=True)
    spec = scipy.fft.rfft(du, nfft, axis=1) * scipy.fft.rfft(K, nfft, axis=1)
    conv = scipy.fft.irfft(spec, nfft, axis=1)[:, :n]
    return u[:, :1] + conv


_LAG_PARAMS = (
    Parameter("wn", "rad/s", "natural frequency of the second-order response lag", linear=False),
    Parameter("zeta", "1", "damping ratio of the second-order response lag", linear=False),
)

ZETA_BOUNDS = (0.1, 2.0)
"""Search range of the lag's damping ratio: lightly damped to well overdamped."""

WN_NYQUIST_MULTIPLE = 4.0
"""The lag's natural frequency is searched up to this multiple of the Nyquist frequency
(``pi / dt`` rad/s) of the coarsest run. At 4x even the slow pole of the most damped lag in
:data:`ZETA_BOUNDS`, ``wn (zeta - sqrt(zeta^2 - 1)) = 0.27 wn`` at zeta 2, lies beyond the Nyquist
frequency, so every lag the samples resolve is inside the box; at the top the lag is a sub-sample
delay of ``2 zeta / wn <= 0.32 dt`` (0.016 dt at the lowest zeta: practically the static model,
which the first-order hold reaches as ``wn -> inf``). Higher would only spread a linearly scaled
swarm over lags the data cannot tell apart."""


class LaggedModel(HitchModel):
    """A static hitch model followed by a second-order response lag.

    ``F_xh = L_{wn, zeta}[F_base]`` with ``L`` the system ``wn^2 / (s^2 + 2 zeta wn s + wn^2)``,
    at rest in steady state with the first sample (``F_xh[0] = F_base[0]``). The lag is linear,
    so for fixed ``(wn, zeta)`` the model stays linear in the base coefficients: :meth:`design`
    returns the lagged design columns ``(P, n, k)``.

    Discretisation: first-order (triangle) hold, :func:`second_order_foh_kernel`. It is exact
    when the input is linear between samples, the natural reading of smooth recorded channels,
    keeps the exact poles ``e^{p dt}`` and unit DC gain, and has direct feedthrough, so as
    ``wn -> inf`` the lag vanishes and the model becomes its static base; a zero-order hold
    instead delays the output by one sample however fast the lag (``S[0] = 0``: ``y[k] ->
    u[k-1]``), which put the static fit out of the lagged model's reach. Tustin also has
    feedthrough but warps the frequency axis (pre-warping matches a single frequency and breaks
    down as ``wn`` nears the Nyquist frequency) and does not reproduce the sampled step response.

    Parameters
    ----------
    base
        The static model lagged: ``"velocity"`` (default), ``"legacy"`` or ``"two-mode"``.
    blend_width_mps2
        Passed to a ``two-mode`` base.
    **options
        F_zh options of :class:`HitchModel`.
    """

    name = "lagged"
    description = ("thesis Eq. 5 followed by a second-order response lag (natural frequency wn, "
                   "damping ratio zeta)")
    BASES = ("velocity", "legacy", "two-mode")

    def __init__(self, *, base: str = "velocity", blend_width_mps2: float | None = None,
                 **options) -> None:
        if base not in self.BASES:
            raise ValueError(f"lagged base must be one of {', '.join(self.BASES)}, not {base!r}")
        base_opts = {}
        if blend_width_mps2 is not None:
            if base != "two-mode":
                raise ValueError("blend_width_mps2 applies to a two-mode base only")
            base_opts["blend_width_mps2"] = blend_width_mps2
        self.base = MODELS[base](**base_opts)
        super().__init__(**options)

    def _linear_parameters(self) -> tuple[Parameter, ...]:
        return self.base._linear_parameters()

    def _column_roles(self) -> tuple[str, ...]:
        return self.base._column_roles()

    def _columns(self, signals, fz_N):
        return self.base._columns(signals, fz_N)

    def _dynamic_parameters(self) -> tuple[Parameter, ...]:
        return _LAG_PARAMS

    def response_kernel(self, theta_dyn, dt_s, n):
        theta_dyn = np.atleast_2d(theta_dyn)
        return second_order_foh_kernel(theta_dyn[:, 0], theta_dyn[:, 1], dt_s, n)

    def _dynamic_bounds(self, runs):
        dt_max = max(r.dt_s for r in runs)
        duration = min(float(r.time_s[-1] - r.time_s[0]) for r in runs)
        hi = WN_NYQUIST_MULTIPLE * math.pi / dt_max
        lo = min(2.0 * math.pi / duration, 0.1 * hi)
        return np.array([lo, ZETA_BOUNDS[0]]), np.array([hi, ZETA_BOUNDS[1]])

    def _option_dict(self) -> dict[str, Any]:
        return {"base": self.base.name, **self.base._option_dict()}


MODELS: dict[str, type[HitchModel]] = {}


def register(cls: type[HitchModel]) -> type[HitchModel]:
    """Add a model class to the catalogue under its :attr:`~HitchModel.name`."""
    MODELS[cls.name] = cls
    return cls


for _cls in (VelocityModel, LegacyModel, TwoModeModel, LaggedModel):
    register(_cls)


def get_model(name: str, **options) -> HitchModel:
    """An instance of the catalogue's model ``name`` with ``options``.

    Raises
    ------
    KeyError
        With the list of known names.
    ValueError
        An option the model does not take, or a bad option value.
    """
    try:
        cls = MODELS[name]
    except KeyError:
        raise KeyError(f"unknown hitch model {name!r}; known: {', '.join(sorted(MODELS))}") from None
    try:
        return cls(**options)
    except TypeError as exc:
        raise ValueError(f"hitch model {name!r}: {exc}") from None
