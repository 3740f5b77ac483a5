"""Plain reference implementations of the hitch models: the yardstick of tests and benchmarks.

Everything here is written the slow, obvious way, independently of :mod:`model.hitch`'s design
matrices, FFT convolutions and closed-form step responses: a Python loop over particles, each
particle's F_xh written out term by term by the model's own plain reference
(:meth:`~model.hitch.HitchModel.naive_static`: thesis Eq. 5 for the built-in models), F_zh from
:func:`model.load_transfer.hitch_fz_N` per particle, and for ``lagged`` a loop over samples that
steps the first-order-hold discretisation of the lag ODE (:func:`model.hitch.lag.naive_lag`,
state matrices from a matrix exponential). Nothing here names a model. Never use it for
fitting.

:func:`synthetic_braking_run` makes braking-like runs in memory (speed ramping down from the
initial speed, TruckSim channel names and units) for the tests and benchmarks.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from model.hitch import HitchModel
from model.hitch.lag import naive_lag
from model.load_transfer import hitch_fz_N
from model.run import Run, run_from_arrays
from model.units import G0
from model.vehicle import TABLE1, semitrailer_mass_kg

__all__ = [
    "naive_lag",
    "naive_predict",
    "naive_predict_one",
    "naive_residual_rms",
    "synthetic_braking_run",
]


def naive_predict_one(model: HitchModel, theta_row: Sequence[float], run: Run) -> np.ndarray:
    """Predicted F_xh (N) of one particle over one run, ``(n_samples,)``.

    F_zh is computed here (measured, or :func:`model.load_transfer.hitch_fz_N` with the
    particle's K2); the terms and the dynamics are the model's own plain reference
    (:meth:`~model.hitch.HitchModel.naive_static`, :meth:`~model.hitch.HitchModel.naive_output`).
    """
    p = dict(zip(model.param_names, (float(t) for t in theta_row), strict=True))
    signals = {role: run.signal(role) for role in model._column_roles()}
    if model.fz_source == "measured":
        fz = run.hitch_fz_N
    else:
        vehicle = model.vehicle.with_semitrailer_mass(
            semitrailer_mass_kg(run.payload_kg, model.trailer_tare_kg))
        a_x2 = run.trailer_accel_mps2 if run.trailer_accel_mps2 is not None else run.accel_mps2
        fz = hitch_fz_N(vehicle, a_x2, math.radians(model.grade_deg), K2=p["K2"])
    u = model.naive_static(p, signals, fz)
    u = model.naive_output(u, p, run.dt_s)
    return np.asarray(u, dtype=np.float64)


def naive_predict(model: HitchModel, theta, run: Run) -> np.ndarray:
    """``(P, n_samples)``, one particle at a time."""
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    out = np.empty((theta.shape[0], run.n_samples))
    for i in range(theta.shape[0]):
        out[i] = naive_predict_one(model, theta[i], run)
    return out


def naive_residual_rms(
    model: HitchModel,
    theta,
    runs: Sequence[Run],
    *,
    window_s: tuple[float | None, float | None] | None = None,
    weights: Mapping[str, float] | None = None,
) -> np.ndarray:
    """``sqrt(sum_r w_r sum_i e_ri^2 / sum_r w_r n_r)`` over the windowed samples, per particle."""
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    weights = dict(weights or {})
    out = np.empty(theta.shape[0])
    for i in range(theta.shape[0]):
        num = den = 0.0
        for run in runs:
            mask = (np.ones(run.n_samples, dtype=bool) if window_s is None
                    else run.window(*window_s))
            w = float(weights.get(run.name, 1.0))
            e = naive_predict_one(model, theta[i], run)[mask] - run.hitch_fx_N[mask]
            num += w * float(np.sum(e * e))
            den += w * int(mask.sum())
        out[i] = math.sqrt(num / den)
    return out


def synthetic_braking_run(
    name: str = "BR20080",
    *,
    payload_kg: float = 20000.0,
    speed_kmh: float = 80.0,
    rate_hz: float = 40.0,
    duration_s: float = 12.0,
    onset_s: float = 1.0,
    peak_decel_g: float = 0.5,
    trailer_accel: bool = False,
    seed: int = 0,
) -> Run:
    """A braking-like run in memory, in TruckSim's channels and VehicleSim units.

    Constant speed until ``onset_s``, then the brake control pressure ``Pbk_Con`` rises after a
    transport delay with a first-order lag to 0.8 MPa, the deceleration follows it up to
    ``peak_decel_g`` and the speed ramps down to a standstill. ``Fz_H`` is the static hitch load
    plus the load transfer and a pitch ripple; ``Fx_H`` the semitrailer's inertia share with a
    speed-dependent part and a damped surge oscillation; small noise on all channels. With
    ``trailer_accel`` an ``Ax_2`` channel (the tractor's deceleration, slightly delayed) is added.
    Not physics: signals of the right shape and size for exercising models.
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * rate_hz))
    dt = 1.0 / rate_hz
    t = np.arange(n) * dt
    tau = np.clip(t - onset_s - 0.1, 0.0, None)
    pressure = 0.8 * (1.0 - np.exp(-tau / 0.18))
    a_cmd = -peak_decel_g * G0 * pressure / 0.8
    v = np.maximum(speed_kmh / 3.6 + np.cumsum(a_cmd) * dt, 0.0)
    a = np.where(v > 0.0, a_cmd, 0.0)
    m2 = semitrailer_mass_kg(payload_kg)
    vehicle = TABLE1.with_semitrailer_mass(m2)
    ripple = np.exp(-tau / 1.5) * np.sin(2 * np.pi * 1.3 * tau) * (tau > 0)
    fz = hitch_fz_N(vehicle, a, K2=0.95) + 4e3 * ripple + 150.0 * rng.standard_normal(n)
    fx = (0.42 * m2 * a - 120.0 * v - 9e3 * pressure + 6e3 * ripple
          + 200.0 * rng.standard_normal(n))
    channels = {
        "Vx": v * 3.6 + 0.01 * rng.standard_normal(n),
        "Ax": a / G0 + 2e-3 * rng.standard_normal(n),
        "Fx_H": fx,
        "Fz_H": fz,
        "Pbk_Con": pressure + 1e-3 * rng.standard_normal(n),
    }
    if trailer_accel:
        delay = max(1, int(round(0.05 * rate_hz)))
        a2 = np.concatenate([np.full(delay, a[0]), a[:-delay]])
        channels["Ax_2"] = a2 / G0 + 2e-3 * rng.standard_normal(n)
    return run_from_arrays(name, t, channels, payload_kg=payload_kg, speed_kmh=speed_kmh)
