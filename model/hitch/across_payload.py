"""One model across payloads: every linear coefficient a straight line in the semitrailer mass.

``theta_k(m2) = theta_k_0 + theta_k_m2 * m2`` for each linear coefficient ``theta_k`` of a base
model, with ``m2`` the semitrailer mass of the run (its tare, the base model's
``trailer_tare_kg``, plus the run's payload). The base model's nonlinear parameters (a lag's
``tau`` and ``zeta``, ``K2``) are shared by every payload. Because
``theta_k(m2) x_k = theta_k_0 x_k + theta_k_m2 (m2 x_k)``, the model is the base model with each
design column doubled, the copy scaled by the run's ``m2``: linear in its coefficients wherever
the base model is, so the fitting engine's linear machinery (sufficient statistics, the
least-squares oracle) applies unchanged, and one fit over the runs of every payload finds all
the lines at once.

Not a catalogue model of its own: a fit asks for it with the fit option
``payload_model="linear"`` on any catalogue model without static nonlinear parameters, and the
report names the base model.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from model.errors import RunFormatError
from model.hitch.base import HitchModel, LoopForm, Nesting, Parameter
from model.hitch.inputs import RunInputs
from model.run import Run
from model.vehicle import semitrailer_mass_kg

__all__ = ["INTERCEPT_SUFFIX", "SLOPE_SUFFIX", "AcrossPayloadModel", "line_names"]

INTERCEPT_SUFFIX = "_0"
"""Suffix of a coefficient's value at ``m2 = 0`` (the line's intercept)."""

SLOPE_SUFFIX = "_m2"
"""Suffix of a coefficient's change per kg of semitrailer mass (the line's slope)."""


def line_names(name: str) -> tuple[str, str]:
    """The intercept's and the slope's parameter names of base coefficient ``name``."""
    return name + INTERCEPT_SUFFIX, name + SLOPE_SUFFIX


def _slope_unit(unit: str) -> str:
    if unit in ("1", ""):
        return "1/kg"
    if unit == "kg":
        return "1"
    return f"{unit}/kg"


class AcrossPayloadModel(HitchModel):
    """``base`` with every linear coefficient linear in the semitrailer mass ``m2``.

    Parameters
    ----------
    base
        A built catalogue model without static nonlinear parameters (its F_zh options, tare and
        vehicle are used as they are).

    Raises
    ------
    ValueError
        A base model with static nonlinear parameters (whose design columns are not fixed
        functions of the run, so they cannot be scaled by ``m2`` once).
    """

    def __init__(self, base: HitchModel) -> None:
        if base.n_static_nonlinear:
            names = [p.name for p in base._static_nonlinear_parameters()]
            raise ValueError(f"payload_model 'linear' needs a model whose design columns do not "
                             f"depend on nonlinear parameters; {base.name!r} has {names}")
        self.base = base
        self.name = base.name
        self.description = f"{base.description}, every coefficient linear in the semitrailer mass"
        super().__init__(**base._fz_options())

    # -- the base model's columns, doubled ------------------------------------------------
    def _linear_parameters(self) -> tuple[Parameter, ...]:
        out: list[Parameter] = []
        for p in self.base._linear_parameters():
            a, b = line_names(p.name)
            # No domain: the line may leave the base coefficient's domain far from the data.
            out.append(Parameter(a, p.unit, f"{p.description}: value at m2 = 0 (the line's "
                                 "intercept)"))
            out.append(Parameter(b, _slope_unit(p.unit), f"{p.description}: change per kg of "
                                 "semitrailer mass (the line's slope)"))
        return tuple(out)

    def _column_roles(self) -> tuple[str, ...]:
        return self.base._column_roles()

    def _dynamic_parameters(self) -> tuple[Parameter, ...]:
        return self.base._dynamic_parameters()

    def _dynamic_bounds(self, runs: Sequence[Run]) -> tuple[np.ndarray, np.ndarray]:
        return self.base._dynamic_bounds(runs)

    def response_kernel(self, theta_dyn, dt_s, n):
        return self.base.response_kernel(theta_dyn, dt_s, n)

    def semitrailer_mass_kg(self, run: Run) -> float:
        """The run's ``m2`` (kg): the tare plus its payload.

        Raises
        ------
        RunFormatError
            The run has no payload.
        """
        if run.payload_kg is None:
            raise RunFormatError(
                "one model across payloads needs each run's payload (its coefficients depend on "
                "the semitrailer mass, tare + payload): give payload_kg or name the run BRmmsss",
                source=run.raw.source)
        return float(semitrailer_mass_kg(run.payload_kg, self.base.trailer_tare_kg))

    def prepare(self, run: Run) -> RunInputs:
        inp = self.base.prepare(run)
        m2 = self.semitrailer_mass_kg(run)
        return RunInputs(inp.name, inp.n_samples, inp.dt_s, _doubled(inp.design0, m2),
                         None if inp.design_k2 is None else _doubled(inp.design_k2, m2),
                         inp.hitch_fz_N, {**inp.metadata, "semitrailer_mass_kg": m2})

    def loop_form(self) -> LoopForm | None:
        # the run's base coefficients are the lines at its m2: theta_0 + m2 theta_m2
        form = self.base.loop_form()
        if form is None:
            return None
        k = len(self.base._linear_parameters())
        inner = form.coefficient_map

        def coefficient_map(run: Run) -> np.ndarray:
            M = np.zeros((2 * k, k))
            M[0::2] = np.eye(k)
            M[1::2] = self.semitrailer_mass_kg(run) * np.eye(k)
            return M if inner is None else M @ inner(run)

        return dataclasses.replace(form, coefficient_map=coefficient_map)

    # -- what it means ---------------------------------------------------------------------
    def coefficients_at(self, theta: np.ndarray, m2_kg: float) -> dict[str, float]:
        """The base model's parameter values at semitrailer mass ``m2_kg`` from this model's
        ``theta`` (the lines evaluated; shared nonlinear parameters as they are)."""
        by_name = dict(zip(self.param_names, np.asarray(theta, dtype=np.float64), strict=True))
        out: dict[str, float] = {}
        for name in self.base.param_names:
            a, b = line_names(name)
            out[name] = (by_name[a] + by_name[b] * m2_kg) if a in by_name else by_name[name]
        return out

    def nests(self) -> tuple[Nesting, ...]:
        base = self.base
        names = self.param_names

        def embed(theta_base: np.ndarray) -> np.ndarray:
            theta_base = np.atleast_2d(theta_base)
            by_name = dict(zip(base.param_names, theta_base.T, strict=True))
            out = np.zeros((theta_base.shape[0], len(names)))
            for j, n in enumerate(names):
                if n in by_name:
                    out[:, j] = by_name[n]
                elif n.endswith(INTERCEPT_SUFFIX):
                    out[:, j] = by_name[n[: -len(INTERCEPT_SUFFIX)]]
            return out  # every slope 0

        return (Nesting(base, embed, "one set of coefficients for every payload: every slope "
                        "(…_m2) 0"),)

    def conditioning_hints(self):
        slopes = tuple(n for n in self.param_names if n.endswith(SLOPE_SUFFIX))
        # The base model's hints name its coefficients: here they are the lines' two halves.
        base = tuple((tuple(m for n in names for m in (line_names(n) if n + INTERCEPT_SUFFIX in
                                                       self.param_names else (n,))), why)
                     for names, why in self.base.conditioning_hints())
        return (*base, (slopes, "typical when the payloads are few or close together: a line "
                                "through them is barely determined"))

    def _option_dict(self) -> dict[str, Any]:
        return self.base._option_dict()


def _doubled(design: np.ndarray, m2_kg: float) -> np.ndarray:
    """``[x_1, m2 x_1, x_2, m2 x_2, ...]``: each column beside its copy scaled by ``m2``, in the
    order of :meth:`AcrossPayloadModel._linear_parameters`."""
    out = np.empty((design.shape[0], 2 * design.shape[1]))
    out[:, 0::2] = design
    out[:, 1::2] = m2_kg * design
    return out
