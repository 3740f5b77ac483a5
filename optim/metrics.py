"""Scores of a predicted hitch-force waveform against the reference one.

The thesis's Table 3 metric, :func:`rms_error_pct`, compares magnitudes only (two signals with
the same RMS but different shapes score 0 %); it is reported for comparison with the study, next
to honest waveform metrics of the residual: :func:`rmse`, :func:`nrmse_pct`, :func:`r2` and
:func:`max_abs_error`.
"""

from __future__ import annotations

import numpy as np

from optim.result import PerRunMetrics

__all__ = ["max_abs_error", "nrmse_pct", "per_run_metrics", "r2", "rms", "rms_error_pct", "rmse"]


def _pair(model: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    model = np.asarray(model, dtype=np.float64).ravel()
    reference = np.asarray(reference, dtype=np.float64).ravel()
    if model.shape != reference.shape or model.size == 0:
        raise ValueError(
            f"model and reference must be non-empty and of equal length, got {model.size} and {reference.size}"
        )
    return model, reference


def rms(x: np.ndarray) -> float:
    """Root mean square of ``x``."""
    x = np.asarray(x, dtype=np.float64).ravel()
    return float(np.sqrt(np.mean(x * x)))


def rms_error_pct(model: np.ndarray, reference: np.ndarray) -> float:
    """The thesis's "percentage error": ``|RMS_model - RMS_ref| / RMS_model x 100``.

    Note the denominator is the *model's* RMS, as in the thesis (checked against every row of its
    Table 3). ``nan`` when the model's RMS is 0.
    """
    model, reference = _pair(model, reference)
    rm = rms(model)
    return float(abs(rm - rms(reference)) / rm * 100.0) if rm > 0 else float("nan")


def rmse(model: np.ndarray, reference: np.ndarray) -> float:
    """RMS of the residual ``model - reference``."""
    model, reference = _pair(model, reference)
    return rms(model - reference)


def nrmse_pct(model: np.ndarray, reference: np.ndarray) -> float:
    """:func:`rmse` as a percentage of the reference's RMS (``nan`` for a zero reference)."""
    model, reference = _pair(model, reference)
    rr = rms(reference)
    return float(rmse(model, reference) / rr * 100.0) if rr > 0 else float("nan")


def r2(model: np.ndarray, reference: np.ndarray) -> float:
    """Coefficient of determination ``1 - SS_res / SS_tot`` (``SS_tot`` about the reference's mean;
    ``nan`` for a constant reference). Negative when the model is worse than the mean."""
    model, reference = _pair(model, reference)
    ss_tot = float(np.sum((reference - reference.mean()) ** 2))
    ss_res = float(np.sum((model - reference) ** 2))
    return 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan")


def max_abs_error(model: np.ndarray, reference: np.ndarray) -> float:
    """Largest ``|model - reference|``."""
    model, reference = _pair(model, reference)
    return float(np.max(np.abs(model - reference)))


def per_run_metrics(
    name: str,
    speed_kmh: float | None,
    model: np.ndarray,
    reference: np.ndarray,
    *,
    weight: float = 1.0,
) -> PerRunMetrics:
    """All the scores of one run, as the report's ``per_run`` entry."""
    model, reference = _pair(model, reference)
    return PerRunMetrics(
        name=name,
        speed_kmh=speed_kmh,
        rms_model_N=rms(model),
        rms_reference_N=rms(reference),
        rms_error_pct=rms_error_pct(model, reference),
        rmse_N=rmse(model, reference),
        nrmse_pct=nrmse_pct(model, reference),
        r2=r2(model, reference),
        max_abs_error_N=max_abs_error(model, reference),
        n_samples=int(model.size),
        weight=float(weight),
    )
