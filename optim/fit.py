"""Fit hitch models to runs: one fit per load case, with oracle, polish, validation, comparison.

Work in progress: the signature and :class:`FitOptions` are the team contract.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from model.run import Run
from optim.result import FitCancelled, FitInputError, FitProgress, FitReport

__all__ = ["FitCancelled", "FitInputError", "FitOptions", "FitProgress", "FitReport", "fit_runs"]

ProgressCallback = Callable[[FitProgress], "bool | None"]


@dataclass(frozen=True)
class FitOptions:
    """How to fit.

    Attributes
    ----------
    model, model_options
        Catalogue name and options (``fz_source``, ...) of the primary model.
    compare
        Models also fitted on the same runs, for the comparison (default the thesis's old model).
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
        Wall-time budget for each swarm (``None``: iterations only).
    ftol, stall_iterations
        Stall stop: a restart ends when the best cost improved by less than ``ftol`` (relative)
        over ``stall_iterations`` iterations.
    polish
        Local least-squares refinement from the PSO best (also gives the standard errors).
    method
        ``"auto"``, ``"full"`` (PSO over every free parameter) or ``"separable"`` (PSO over the
        nonlinear parameters, least squares for the linear ones per particle). ``"auto"`` picks
        sufficient statistics for linear models and the benchmark's winner for nonlinear ones.
    """

    model: str = "velocity"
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
    ftol: float = 1e-6
    stall_iterations: int = 25
    polish: bool = True
    method: str = "auto"


def fit_runs(
    runs: Sequence[Run],
    options: FitOptions = FitOptions(),  # noqa: B008 - frozen, so a shared default is safe
    *,
    callback: ProgressCallback | None = None,
) -> FitReport:
    """Fit ``options.model`` to ``runs``, one fit per load case (payload).

    Parameters
    ----------
    runs
        The runs; each needs ``payload_kg`` unless ``options.single_group``.
    options
        :class:`FitOptions`.
    callback
        Called with a :class:`FitProgress` after every PSO iteration; returning ``True`` cancels.

    Returns
    -------
    FitReport

    Raises
    ------
    FitInputError
        No runs, a run without payload, an unknown model or parameter name, bad bounds.
    FitCancelled
        When the callback returned ``True``.
    """
    raise NotImplementedError("fit_runs is being written")
