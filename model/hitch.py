"""Hitch-force models: the catalogue the service fits.

A model maps a run's recorded inputs (speed, acceleration, displacement, vertical hitch force,
brake signal) and a coefficient vector to the predicted longitudinal hitch force F_xh (N), for a
whole swarm of coefficient vectors at once.

Adding a model means writing one subclass of :class:`HitchModel` and registering it with
:func:`register`.

Conventions
-----------
``theta`` is always ``(n_particles, n_params)`` in the order of :attr:`HitchModel.param_names`;
predictions are ``(n_particles, n_samples)``. Parameters come in two kinds: *linear* ones, which the
prediction is linear in (for fixed nonlinear ones), and *nonlinear* ones (a lag's natural
frequency, K2 inside F_zh). For the linear part, :meth:`HitchModel.design` gives the design matrix
so that ``predict(theta) == design(theta_nl) @ theta_lin``; optimisers use that for sufficient
statistics, least-squares oracles and separable fits.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from model.run import Run

__all__ = [
    "HitchModel",
    "Parameter",
    "VelocityModel",
    "LegacyModel",
    "MODELS",
    "get_model",
    "register",
]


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


class HitchModel(ABC):
    """Base class of the catalogue. Subclasses set :attr:`name`, :attr:`description`, and
    :attr:`parameters` (in ``__init__`` when options change them)."""

    name: str = ""
    description: str = ""
    parameters: tuple[Parameter, ...] = ()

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

    def options(self) -> dict:
        """The options this instance was built with (for reports)."""
        return {}

    # -- evaluation ------------------------------------------------------------------------
    @abstractmethod
    def required_roles(self) -> tuple[str, ...]:
        """Run roles the model reads (besides ``hitch_fx``, the target)."""

    @abstractmethod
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
            when ``theta_nl`` is given.
        """

    def predict(self, theta: np.ndarray, run: Run) -> np.ndarray:
        """Predicted F_xh (N), ``(n_particles, n_samples)`` for ``theta`` ``(n_particles, n_params)``."""
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        lin = theta[:, self.linear_index]
        if self.is_linear:
            return lin @ self.design(run).T
        X = self.design(run, theta[:, self.nonlinear_index])
        return np.einsum("psk,pk->ps", X, lin)

    def default_bounds(self, runs: Sequence[Run]) -> tuple[np.ndarray, np.ndarray]:
        """Sign-free search bounds scaled from the data.

        For each linear coefficient the bound is the value that alone would explain ten times the
        RMS hitch force with the RMS of its regressor: ``10 rms(F_xh) / rms(x_j)``, symmetric about
        zero. Subclasses bound their nonlinear parameters.
        """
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
        """Bounds of the nonlinear parameters (models with any must override)."""
        raise NotImplementedError(f"{self.name} has nonlinear parameters and must bound them")


# -- the thesis's linear models ------------------------------------------------------------

_VELOCITY_PARAMS = (
    Parameter("A21", "N s/m", "velocity coefficient (-A21 v)"),
    Parameter("A22", "kg", "acceleration coefficient (-A22 a), of the order of the semitrailer mass"),
    Parameter("A23", "N/m", "displacement coefficient (+A23 x)"),
    Parameter("B24", "1", "vertical hitch force coefficient (-B24 F_zh)"),
    Parameter("C25", "N/MPa", "brake signal coefficient (-C25 S_br)"),
    Parameter("O_ff", "N", "offset (-O_ff)"),
)


def _velocity_columns(run: Run) -> np.ndarray:
    """Columns of thesis Eq. 5 with their signs: [-v, -a, +x, -F_zh, -S_br, -1]."""
    v = run.signal("speed")
    return np.column_stack([
        -v,
        -run.signal("accel"),
        run.signal("displacement"),
        -run.signal("hitch_fz"),
        -run.signal("brake"),
        -np.ones_like(v),
    ])


class VelocityModel(HitchModel):
    """Thesis Eq. 5: F_xh = -A21 v - A22 a + A23 x - B24 F_zh - C25 S_br - O_ff."""

    name = "velocity"
    description = "thesis Eq. 5, the new braking hitch model with a velocity term"
    parameters = _VELOCITY_PARAMS

    def required_roles(self) -> tuple[str, ...]:
        return ("speed", "accel", "displacement", "hitch_fz", "brake")

    def design(self, run: Run, theta_nl: np.ndarray | None = None) -> np.ndarray:
        return _velocity_columns(run)


class LegacyModel(HitchModel):
    """The model the thesis improved on: Eq. 5 without the velocity term."""

    name = "legacy"
    description = "thesis Eq. 5 without the velocity term (the old model)"
    parameters = _VELOCITY_PARAMS[1:]

    def required_roles(self) -> tuple[str, ...]:
        return ("accel", "displacement", "hitch_fz", "brake")

    def design(self, run: Run, theta_nl: np.ndarray | None = None) -> np.ndarray:
        return _velocity_columns(run)[:, 1:]


MODELS: dict[str, type[HitchModel]] = {}


def register(cls: type[HitchModel]) -> type[HitchModel]:
    """Add a model class to the catalogue under its :attr:`~HitchModel.name`."""
    MODELS[cls.name] = cls
    return cls


register(VelocityModel)
register(LegacyModel)


def get_model(name: str, **options) -> HitchModel:
    """An instance of the catalogue's model ``name`` with ``options``.

    Raises
    ------
    KeyError
        With the list of known names.
    """
    try:
        cls = MODELS[name]
    except KeyError:
        raise KeyError(f"unknown hitch model {name!r}; known: {', '.join(sorted(MODELS))}") from None
    return cls(**options)
