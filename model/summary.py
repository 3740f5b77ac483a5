"""The summary of one run: what ``hitchfit inspect --json`` prints and the service stores.

Works on any readable run: what the channels cannot give (a CarSim run has no hitch force) is
``None``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from model.jsonsafe import json_safe
from model.run import ROLE_QUANTITIES, Run
from model.units import G0, VEHICLESIM_DEFAULTS

__all__ = ["STATIC_WINDOW_S", "summarize"]

STATIC_WINDOW_S = 1.0
"""Without a brake channel, static F_zh is the mean over this first stretch of the run."""


def summarize(run: Run) -> dict[str, Any]:
    """The summary record of one run (JSON-safe).

    Parameters
    ----------
    run
        Any run, even one too short to fit.

    Returns
    -------
    dict
        ``name``, ``format``, ``n_samples``, ``duration_s``, ``sample_interval_s``, ``channels``
        (every channel of the file with its unit; a channel a role reads without a stated unit
        shows the unit the run assumed), ``payload_kg``, ``speed_kmh``, ``brake_onset_s``,
        ``peak_decel_g``, ``hitch_fx_min_N`` and ``hitch_fz_static_N``: the mean of F_zh before
        brake onset, or over the first :data:`STATIC_WINDOW_S` seconds when the run has no brake
        channel (or never brakes); ``None`` when braking starts at the first sample.
    """
    t = run.time_s
    role_of = {channel: role for role, channel in run.channels.items()}
    channels = []
    for name, unit in zip(run.raw.names, run.raw.units, strict=True):
        role = role_of.get(name)
        if unit is None and role is not None:
            unit = VEHICLESIM_DEFAULTS[ROLE_QUANTITIES[role]]  # what build_run assumed
        channels.append({"name": name, "units": unit})
    onset = run.brake_onset_s
    decel = None if run.accel_mps2 is None else float(np.max(-run.accel_mps2)) / G0
    fx_min = None if run.hitch_fx_N is None else float(np.min(run.hitch_fx_N))
    fz_static = None
    if run.hitch_fz_N is not None:
        before = t < onset if onset is not None else t < t[0] + STATIC_WINDOW_S
        fz_static = float(np.mean(run.hitch_fz_N[before])) if before.any() else None
    n = run.n_samples
    return json_safe({
        "name": run.name,
        "format": run.format,
        "n_samples": n,
        "duration_s": float(t[-1] - t[0]),
        "sample_interval_s": run.dt_s if n > 1 else None,
        "channels": channels,
        "payload_kg": run.payload_kg,
        "speed_kmh": run.speed_kmh,
        "brake_onset_s": onset,
        "peak_decel_g": decel,
        "hitch_fx_min_N": fx_min,
        "hitch_fz_static_N": fz_static,
    })
