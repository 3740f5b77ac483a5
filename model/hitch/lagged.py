"""``lagged``: a static hitch model followed by a second-order response lag (delay ``tau``, ``zeta``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from model.hitch.base import DerivedQuantity, HitchModel, Nesting, Parameter
from model.hitch.lag import check_delay, lag_kernel_from_delay, naive_lag
from model.hitch.registry import MODELS

__all__ = ["LAG_DELAY", "TAU_MAX_FRACTION", "ZETA_BOUNDS", "LaggedModel"]

LAG_DELAY = "tau"
"""Name of the lag's mean delay ``2 zeta / wn``, the parameter that switches the lag off at 0."""

TAU_MAX_FRACTION = 0.1
"""The lag's delay is searched from 0 (no lag: the base model) up to this fraction of the
shortest run. The brakes' own transport delays and chamber lags are 0.2-0.55 s in all; a lag
that delayed the hitch force by more than a tenth of a 12 s run (1.2 s) would no longer be a
response lag but a model of something else."""

ZETA_BOUNDS = (0.1, 2.0)
"""Search range of the lag's damping ratio: lightly damped to well overdamped."""

_LAG_PARAMS = (
    Parameter("tau", "s", "mean delay 2 zeta / wn of the second-order response lag; searched "
              "from 0, which is no lag at all (exactly the base model), to a tenth of the "
              "shortest run", linear=False, domain=(0.0, math.inf)),
    Parameter("zeta", "1", "damping ratio of the second-order response lag; searched from 0.1 "
              "(lightly damped, ringing) to 2 (overdamped, nearly first order); immaterial at "
              "tau = 0", linear=False, domain=(0.0, math.inf), domain_open_low=True),
)


class LaggedModel(HitchModel):
    """A static hitch model followed by a second-order response lag.

    ``F_xh = L_{wn, zeta}[F_base]`` with ``L`` the system ``wn^2 / (s^2 + 2 zeta wn s + wn^2)``,
    at rest in steady state with the first sample (``F_xh[0] = F_base[0]``). The lag is linear,
    so for fixed lag parameters the model stays linear in the base coefficients: :meth:`design`
    returns the lagged design columns ``(P, n, k)``.

    Parametrisation: the mean delay ``tau = 2 zeta / wn`` (the first moment of the impulse
    response) and ``zeta``; ``wn = 2 zeta / tau`` is reported as a derived quantity. ``tau = 0``
    is no lag, exactly the base model, so the base model's optimum is a point of this model's
    search space (:meth:`nests`) and the fit can never end worse than it; in ``(wn, zeta)`` the
    static model sits at ``wn = inf``, outside any box. ``tau`` is also what the data determine
    best: a lag fast against the inputs acts only through it (``zeta`` then matters little).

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
    description = ("thesis Eq. 5 followed by a second-order response lag (mean delay tau, "
                   "damping ratio zeta; tau = 0 is Eq. 5 itself)")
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

    def loop_form(self):
        # the static part is the base's (a two-mode base keeps its blend); the loop carries the lag
        return self.base.loop_form()

    def response_kernel(self, theta_dyn, dt_s, n):
        theta_dyn = np.atleast_2d(theta_dyn)
        return lag_kernel_from_delay(theta_dyn[:, 0], theta_dyn[:, 1], dt_s, n)

    def response_lag(self, theta_dyn) -> tuple[np.ndarray, np.ndarray]:
        """The lag of each particle as ``(tau, zeta)``, ``(P,)`` each, checked as
        :func:`lag_kernel_from_delay` checks them (``tau = 0``: no lag).

        :class:`model.simulate.LoadCaseSimulator` forms this model's normal equations from the
        lag's two-state realisation (:func:`model.hitch.lag.foh_realization`) and these.
        """
        theta_dyn = np.atleast_2d(np.asarray(theta_dyn, dtype=np.float64))
        return check_delay(theta_dyn[:, 0], theta_dyn[:, 1])

    def _dynamic_bounds(self, runs):
        duration = min(float(r.time_s[-1] - r.time_s[0]) for r in runs)
        tau_max = TAU_MAX_FRACTION * duration if duration > 0 else 1.0
        return np.array([0.0, ZETA_BOUNDS[0]]), np.array([tau_max, ZETA_BOUNDS[1]])

    def nests(self) -> tuple[Nesting, ...]:
        base = type(self.base)(**self.base._option_dict(), **self._fz_options())
        names = self.param_names
        zeta_mid = float(np.sqrt(ZETA_BOUNDS[0] * ZETA_BOUNDS[1]))

        def embed(theta_base: np.ndarray) -> np.ndarray:
            theta_base = np.atleast_2d(theta_base)
            out = np.empty((theta_base.shape[0], len(names)))
            by_name = dict(zip(base.param_names, theta_base.T, strict=True))
            for j, n in enumerate(names):
                out[:, j] = by_name.get(n, 0.0 if n == "tau" else zeta_mid)
            return out

        return (Nesting(base, embed, "no lag: tau = 0 (zeta is then immaterial)"),)

    def _option_dict(self) -> dict[str, Any]:
        return {"base": self.base.name, **self.base._option_dict()}

    EXAMPLE_OPTIONS: tuple[dict[str, Any], ...] = ({}, {"base": "two-mode"})

    def conditioning_hints(self):
        return (*self.base.conditioning_hints(),
                (("zeta",), "typical of a lag fast against the inputs: it acts only through its "
                            "delay tau, and its damping ratio is barely seen"))

    def identified_combinations(self):
        return self.base.identified_combinations()

    def derived_quantities(self) -> tuple[DerivedQuantity, ...]:
        return (*self.base.derived_quantities(), _NATURAL_FREQUENCY)

    def naive_static(self, p, signals, fz_N):
        return self.base.naive_static(p, signals, fz_N)

    def naive_output(self, u, p, dt_s):
        if p["tau"] == 0:
            return np.asarray(u, dtype=np.float64)
        return naive_lag(u, 2.0 * p["zeta"] / p["tau"], p["zeta"], dt_s)


def _wn(x: np.ndarray) -> float:
    tau, zeta = float(x[0]), float(x[1])
    return 2.0 * zeta / tau if tau > 0 else float("inf")


def _wn_gradient(x: np.ndarray) -> np.ndarray:
    tau, zeta = float(x[0]), float(x[1])
    if tau <= 0:
        return np.array([np.nan, np.nan])
    return np.array([-2.0 * zeta / tau**2, 2.0 / tau])


_NATURAL_FREQUENCY = DerivedQuantity(
    name="wn",
    unit="rad/s",
    description="natural frequency 2 zeta / tau of the response lag (infinite, no lag, at "
                "tau = 0)",
    of=("tau", "zeta"),
    value=_wn,
    gradient=_wn_gradient,
)
