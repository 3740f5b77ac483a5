"""``lagged``: a static hitch model followed by a second-order response lag (``wn``, ``zeta``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from model.hitch.base import HitchModel, IdentifiedCombination, Parameter
from model.hitch.lag import naive_lag, second_order_foh_kernel
from model.hitch.registry import MODELS

__all__ = ["LAG_DELAY", "LaggedModel"]

LAG_DELAY = "lag_delay_s"
"""Name of the lag's effective delay ``2 zeta / wn`` among a fit's derived quantities."""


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

    EXAMPLE_OPTIONS: tuple[dict[str, Any], ...] = ({}, {"base": "two-mode"})

    def conditioning_hints(self):
        return (*self.base.conditioning_hints(),
                (("wn", "zeta"), "typical of a lag fast against the inputs: only its mean delay "
                                 "shows"))

    def identified_combinations(self) -> tuple[IdentifiedCombination, ...]:
        return (*self.base.identified_combinations(), _DELAY)

    def naive_static(self, p, signals, fz_N):
        return self.base.naive_static(p, signals, fz_N)

    def naive_output(self, u, p, dt_s):
        return naive_lag(u, p["wn"], p["zeta"], dt_s)


def _delay_note(c: float, value: float, se: float | None) -> str:
    pm = f" ± {se * 1e3:.3g}" if se is not None else ""
    return (
        f"wn and zeta are {'' if c > 0 else 'anti-'}correlated ({c:+.4f}): on these runs the lag "
        "acts only through its mean delay (it is fast against the inputs, or heavily damped), so "
        "the data do not determine its natural frequency and damping ratio separately (their "
        "values and standard errors are not meaningful), but they do determine its effective "
        f"delay 2 zeta / wn = {value * 1e3:.4g}{pm} ms ({LAG_DELAY})"
    )


_DELAY = IdentifiedCombination(
    name=LAG_DELAY,
    unit="s",
    description="effective delay 2 zeta / wn of the response lag (identified even when wn and "
                "zeta separately are not)",
    of=("wn", "zeta"),
    value=lambda x: 2.0 * float(x[1]) / float(x[0]),
    gradient=lambda x: np.array([-2.0 * float(x[1]) / float(x[0])**2, 2.0 / float(x[0])]),
    note=_delay_note,
)
"""``2 zeta / wn`` is the first moment (mean delay) of the lag's impulse response:
``wn^2 / (s^2 + 2 zeta wn s + wn^2) = 1 - (2 zeta / wn) s + O(s^2)``. A lag fast against the
inputs (or heavily damped, nearly first order with that time constant) acts on them through this
term alone, so the data fix the delay and leave ``wn`` and ``zeta`` free to trade along it
(|correlation| near 1). Its gradient ``(-2 zeta / wn^2, 2 / wn)`` is orthogonal to the trade-off
direction ``(wn, zeta)``, so the delta method's standard error stays finite when the two
parameters' errors are huge."""
