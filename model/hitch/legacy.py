"""``legacy``: the model the thesis improved on, Eq. 5 without the velocity term."""

from __future__ import annotations

import numpy as np

from model.hitch.base import HitchModel, Parameter
from model.hitch.velocity import QUASI_STATIC_FZ_HINT, VELOCITY_PARAMS, eq5_by_terms

__all__ = ["LegacyModel"]


class LegacyModel(HitchModel):
    """The model the thesis improved on: Eq. 5 without the velocity term."""

    name = "legacy"
    description = "thesis Eq. 5 without the velocity term (the old model)"

    def _linear_parameters(self) -> tuple[Parameter, ...]:
        return VELOCITY_PARAMS[1:]

    def _column_roles(self) -> tuple[str, ...]:
        return ("accel", "displacement", "brake")

    def _columns(self, signals, fz_N):
        a = signals["accel"]
        return np.column_stack([-a, signals["displacement"], -fz_N, -signals["brake"],
                                -np.ones_like(a)])

    def conditioning_hints(self):
        return (QUASI_STATIC_FZ_HINT,)

    def naive_static(self, p, signals, fz_N):
        return eq5_by_terms(p, "", signals, fz_N)
