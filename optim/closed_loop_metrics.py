"""How a fitted hitch model behaves in the loop: per-run scores of a closed-loop simulation.

:func:`closed_loop_metrics` scores the trajectories of :func:`model.closed_loop.simulate_loop`
against the recorded runs: the coupling force's waveform error (NRMSE, as the open-loop metrics
of :mod:`optim.metrics`), the speed's RMS error, the stopping distance's error and whether the
loop stayed stable. ``docs/closed-loop.md`` describes the loop.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from model.closed_loop import LoopResult
from optim.metrics import nrmse_pct, rmse

__all__ = ["closed_loop_metrics", "stop_distance_m"]


def stop_distance_m(time_s: np.ndarray, speed_mps: np.ndarray, displacement_m: np.ndarray,
                    onset_s: float | None) -> float:
    """Distance from brake onset to the first standstill after it (m), NaN if the run never stops.

    The standstill is the speed's zero crossing, interpolated between samples; without a known
    onset the distance counts from the first sample.
    """
    t = np.asarray(time_s, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    x = np.asarray(displacement_m, dtype=np.float64)
    onset = t[0] if onset_s is None else float(onset_s)
    after = np.flatnonzero((t > onset) & (v <= 0.0))
    if after.size == 0:
        return math.nan
    k = int(after[0])
    if k == 0 or v[k - 1] == v[k]:
        x_stop = float(x[k])
    else:
        frac = v[k - 1] / (v[k - 1] - v[k])
        x_stop = float(x[k - 1] + frac * (x[k] - x[k - 1]))
    return x_stop - float(np.interp(onset, t, x))


def closed_loop_metrics(result: LoopResult, onsets_s: list[float | None] | None = None,
                        ) -> list[list[dict[str, Any]]]:
    """Closed-loop scores per particle and run.

    Parameters
    ----------
    result
        A closed-loop simulation; its inputs carry the recorded ``speed``, ``displacement`` and
        ``hitch_fx``.
    onsets_s
        Brake onset of each run (``Run.brake_onset_s``), for the stopping distance; ``None``
        counts from each run's first sample.

    Returns
    -------
    list of list of dict
        ``[particle][run]`` -> ``{"fx_nrmse_pct", "speed_rmse_mps", "stop_distance_error_m",
        "stable"}``. An unstable loop scores ``None`` (its trajectory is frozen where it left the
        plausible range, so the numbers would say nothing); a loop or record that does not stop
        has a ``None`` stopping-distance error.
    """
    inp = result.inputs
    missing = [role for role in ("speed", "displacement", "hitch_fx") if role not in inp.signals]
    if missing:
        raise ValueError(f"the loop inputs carry no recorded {', '.join(missing)} to compare with")
    onsets = list(onsets_s) if onsets_s is not None else [None] * inp.n_runs
    if len(onsets) != inp.n_runs:
        raise ValueError(f"{len(onsets)} brake onsets for {inp.n_runs} runs")
    out = []
    for p in range(result.speed_mps.shape[0]):
        row = []
        for i in range(inp.n_runs):
            n = int(inp.n_samples[i])
            if not result.stable[p, i]:
                row.append({"fx_nrmse_pct": None, "speed_rmse_mps": None,
                            "stop_distance_error_m": None, "stable": False})
                continue
            t = inp.time_s[i, :n]
            rec_v, rec_x = inp.signals["speed"][i, :n], inp.signals["displacement"][i, :n]
            loop_v, loop_x = result.speed_mps[p, i, :n], result.displacement_m[p, i, :n]
            stop_err = (stop_distance_m(t, loop_v, loop_x, onsets[i])
                        - stop_distance_m(t, rec_v, rec_x, onsets[i]))
            row.append({
                "fx_nrmse_pct": nrmse_pct(result.hitch_fx_N[p, i, :n], inp.signals["hitch_fx"][i, :n]),
                "speed_rmse_mps": rmse(loop_v, rec_v),
                "stop_distance_error_m": None if math.isnan(stop_err) else float(stop_err),
                "stable": True,
            })
        out.append(row)
    return out
