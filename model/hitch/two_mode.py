"""``two-mode``: braking and towing coefficient sets of Eq. 5, blended by the acceleration."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from scipy.special import expit

from model.hitch.base import HitchModel, LoopForm, Nesting, Parameter
from model.hitch.velocity import (
    VELOCITY_PARAMS,
    VELOCITY_ROLES,
    VelocityModel,
    eq5_by_terms,
    velocity_columns,
)

__all__ = ["TwoModeModel", "braking_weight"]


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
                    for p in VELOCITY_PARAMS]
        return tuple(out)

    def _column_roles(self) -> tuple[str, ...]:
        return VELOCITY_ROLES

    def _columns(self, signals, fz_N):
        X = velocity_columns(signals, fz_N)
        w = braking_weight(signals["accel"], self.blend_width_mps2)[:, None]
        return np.concatenate([w * X, (1.0 - w) * X], axis=1)

    def _option_dict(self) -> dict[str, Any]:
        return {"blend_width_mps2": self.blend_width_mps2}

    def loop_form(self) -> LoopForm:
        # The braking and towing sets are each affine: the loop solves the blend itself.
        width = self.blend_width_mps2
        k = len(VELOCITY_PARAMS)

        inv_width = 1.0 / width

        def weight(a):
            # braking_weight's logistic, in as few array operations as the loop's steps allow
            w = expit(a * -inv_width)
            return w, (w * w - w) * inv_width

        return LoopForm(velocity_columns, VELOCITY_ROLES, (np.arange(k), np.arange(k, 2 * k)),
                        weight, logistic_width_mps2=width)

    def nests(self) -> tuple[Nesting, ...]:
        # The two weights sum to 1, so equal sets predict what one velocity set predicts.
        velocity = VelocityModel(**self._fz_options())
        k = len(VELOCITY_PARAMS)

        def embed(theta_v: np.ndarray) -> np.ndarray:
            theta_v = np.atleast_2d(theta_v)
            return np.concatenate([theta_v[:, :k], theta_v[:, :k], theta_v[:, k:]], axis=1)

        return (Nesting(velocity, embed, "equal braking and towing sets"),)

    EXAMPLE_OPTIONS: tuple[dict[str, Any], ...] = ({}, {"blend_width_mps2": 0.5})

    def naive_static(self, p, signals, fz_N):
        # The weight from logaddexp rather than expit: an independent way to the same logistic.
        w_brake = np.exp(-np.logaddexp(0.0, signals["accel"] / self.blend_width_mps2))
        return (w_brake * eq5_by_terms(p, "_brake", signals, fz_N)
                + (1.0 - w_brake) * eq5_by_terms(p, "_tow", signals, fz_N))
