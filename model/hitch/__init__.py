"""Hitch-force models: the catalogue the service fits.

The package: :mod:`~model.hitch.base` (the base class and the evaluation engine),
:mod:`~model.hitch.inputs` (a run as a model reads it, the step kernels of a swarm),
:mod:`~model.hitch.registry` (the catalogue), :mod:`~model.hitch.lag` (the response lag's
mathematics), and one module per model (:mod:`~model.hitch.velocity`,
:mod:`~model.hitch.legacy`, :mod:`~model.hitch.two_mode`, :mod:`~model.hitch.lagged`).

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
    with mean delay ``tau`` (s) and damping ratio ``zeta``: nonlinear in those two, ``tau = 0``
    exactly its base model; the natural frequency ``wn = 2 zeta / tau`` is a derived quantity.

Every model takes ``fz_source="measured"`` (TruckSim ``Fz_H``) or ``"load-transfer"`` (thesis
Eq. 1-2, see :mod:`model.load_transfer`, with the semitrailer mass tare + the run's payload and a
nonlinear parameter ``K2``).

Adding a model
--------------
Write one subclass of :class:`HitchModel` that sets :attr:`~HitchModel.name` and
:attr:`~HitchModel.description` and implements :meth:`~HitchModel._linear_parameters`,
:meth:`~HitchModel._column_roles` and :meth:`~HitchModel._columns` (the design columns, affine in
F_zh); register it with :func:`register`. A model that contains a simpler one says so in
:meth:`~HitchModel.nests` (the fit then never ends above the simpler model's optimum). The F_zh source, K2, swarm evaluation and bounds come
from the base class. A model with its own dynamics also overrides
:meth:`~HitchModel._dynamic_parameters`, :meth:`~HitchModel.response_kernel` and
:meth:`~HitchModel._dynamic_bounds`. What the fit report says about a model (identified
combinations of parameters, hints on ill-conditioning) and its plain reference for tests
(:mod:`model.hitch_naive`) are hooks of the class too, with generic defaults; see
:class:`~model.hitch.base.HitchModel`. The closed loop (:mod:`model.closed_loop`) reads a model
through :meth:`~HitchModel.loop_form` (its columns as affine blocks; the default suits a model
whose columns are affine in the tractor's states, a blend of such forces says so). A model in
another package is registered through the
entry-point group ``hitchfit.models`` (:func:`~model.hitch.registry.load_entry_points`, called on
import; what failed to load is in ``ENTRY_POINT_PROBLEMS``).
"""

from model.hitch.base import (
    FZ_SOURCES,
    DerivedQuantity,
    HitchModel,
    IdentifiedCombination,
    LoopForm,
    Nesting,
    Parameter,
)
from model.hitch.inputs import RunInputs, StepKernel
from model.hitch.lag import (
    apply_response,
    lag_kernel_from_delay,
    second_order_foh_kernel,
    second_order_step_response,
)
from model.hitch.lagged import LAG_DELAY, LaggedModel
from model.hitch.legacy import LegacyModel
from model.hitch.registry import ENTRY_POINT_GROUP, MODELS, get_model, load_entry_points, register
from model.hitch.two_mode import TwoModeModel, braking_weight
from model.hitch.velocity import VelocityModel

__all__ = [
    "ENTRY_POINT_GROUP",
    "ENTRY_POINT_PROBLEMS",
    "FZ_SOURCES",
    "LAG_DELAY",
    "MODELS",
    "DerivedQuantity",
    "HitchModel",
    "IdentifiedCombination",
    "LaggedModel",
    "LegacyModel",
    "LoopForm",
    "Nesting",
    "Parameter",
    "RunInputs",
    "StepKernel",
    "TwoModeModel",
    "VelocityModel",
    "apply_response",
    "braking_weight",
    "get_model",
    "lag_kernel_from_delay",
    "load_entry_points",
    "register",
    "second_order_foh_kernel",
    "second_order_step_response",
]

for _cls in (VelocityModel, LegacyModel, TwoModeModel, LaggedModel):
    register(_cls)

ENTRY_POINT_PROBLEMS: list[str] = load_entry_points()
"""Why a model another package declares did not load (empty when all did)."""
