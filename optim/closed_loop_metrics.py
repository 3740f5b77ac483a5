"""How a fitted hitch model behaves in the loop: per-run scores of a closed-loop simulation.

:func:`closed_loop_metrics` scores the trajectories of :func:`model.closed_loop.simulate_loop`
against the recorded runs: the coupling force's waveform error (NRMSE, as the open-loop metrics
of :mod:`optim.metrics`), the speed's RMS error, the stopping distance's error and whether the
loop stayed stable. ``docs/closed-loop.md`` describes the loop.

:func:`evaluate_closed_loop` is what a report runs per fitted model and load case: one loop of
the fitted coefficients (a single particle) over the load case's runs that carry the loop's
inputs, scored per run and summarised (:func:`summarize`). A model the loop does not support, or
runs without the tractor's tyre forces, give "not available" with the reason, never an error.
"""

from __future__ import annotations

import json
import math
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from model.closed_loop import LoopInputs, LoopResult, prepare_loop, simulate_loop
from model.errors import RunFormatError
from model.hitch import HitchModel
from model.jsonsafe import json_safe
from model.run import Run
from optim.metrics import nrmse_pct, rmse

__all__ = ["LoopEvaluation", "closed_loop_metrics", "evaluate_closed_loop", "loop_inputs",
           "stop_distance_m", "summarize"]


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


def _unstable_entry(result: LoopResult, p: int, i: int) -> dict[str, Any]:
    at = float(result.unstable_at_s[p, i])
    return {"fx_nrmse_pct": None, "speed_rmse_mps": None, "stop_distance_error_m": None,
            "stable": False, "reason": result.reason_text(p, i),
            "unstable_at_s": None if math.isnan(at) else at}


def summarize(per_run: Sequence[dict[str, Any] | None]) -> dict[str, Any]:
    """A load case's summary of per-run closed-loop scores (``None`` entries: runs not looped).

    Returns
    -------
    dict
        ``runs`` (looped), ``stable``, ``unstable``, ``without_inputs``; over the stable runs the
        mean and largest ``fx_nrmse_pct`` and ``speed_rmse_mps``, and the mean and largest
        ``|stop_distance_error_m|`` (over the runs whose loop and record both stop); ``None``
        where no run gives one.
    """
    looped = [d for d in per_run if d is not None]
    stable = [d for d in looped if d["stable"]]

    def stat(key: str, fn, absolute: bool = False) -> float | None:
        vals = [d[key] for d in stable if d.get(key) is not None]
        vals = [abs(v) for v in vals] if absolute else vals
        return float(fn(vals)) if vals else None

    return {
        "runs": len(looped),
        "stable": len(stable),
        "unstable": len(looped) - len(stable),
        "without_inputs": len(per_run) - len(looped),
        "fx_nrmse_pct_mean": stat("fx_nrmse_pct", np.mean),
        "fx_nrmse_pct_max": stat("fx_nrmse_pct", np.max),
        "speed_rmse_mps_mean": stat("speed_rmse_mps", np.mean),
        "speed_rmse_mps_max": stat("speed_rmse_mps", np.max),
        "stop_distance_error_m_mean_abs": stat("stop_distance_error_m", np.mean, True),
        "stop_distance_error_m_max_abs": stat("stop_distance_error_m", np.max, True),
    }


@dataclass
class LoopEvaluation:
    """One coefficient set of one model in the closed loop over a load case's runs.

    Attributes
    ----------
    model
        The model's name.
    mode
        The loop's input mode.
    available
        Whether the loop ran (on at least one run).
    reason
        Why it did not (``None`` when it ran).
    per_run
        Run name -> scores (:func:`closed_loop_metrics`, plus ``reason`` and ``unstable_at_s``
        for an unstable loop), ``None`` for a run not looped, in the runs' order.
    without_inputs
        Run name -> why it was not looped (a channel the loop needs is missing).
    summary
        :func:`summarize` of ``per_run`` (``None`` when not available).
    result
        The loop itself (not serialised: the plots' series), ``None`` when not available.
    """

    model: str
    mode: str
    available: bool
    reason: str | None = None
    per_run: dict[str, dict[str, Any] | None] = field(default_factory=dict)
    without_inputs: dict[str, str] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    result: LoopResult | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe, without the trajectories."""
        return {"model": self.model, "mode": self.mode, "available": self.available,
                "reason": self.reason, "per_run": dict(self.per_run),
                "without_inputs": dict(self.without_inputs), "summary": self.summary}


def loop_inputs(model: HitchModel, runs: Sequence[Run], *, mode: str = "tyre-forces",
                ) -> tuple[LoopInputs | None, list[Run], dict[str, str], str | None]:
    """The loop's inputs for the runs that have them.

    Returns
    -------
    inputs
        :func:`model.closed_loop.prepare_loop` of the runs that can be looped (``None`` when
        none can, or the model is not supported).
    looped
        Those runs.
    without
        Run name -> why it cannot be looped (the missing channel, named).
    reason
        Why nothing can be looped (the model is not supported in the loop, or no run has the
        inputs), ``None`` otherwise.
    """
    looped: list[Run] = []
    without: dict[str, str] = {}
    for run in runs:
        try:
            # per run, so that one run without tyre forces does not take the others' loop away
            prepare_loop([run], model, mode=mode)
        except RunFormatError as exc:
            without[run.name] = exc.message
            continue
        except ValueError as exc:  # the model (or mode): the same for every run
            return None, [], {}, str(exc)
        looped.append(run)
    if not looped:
        return None, [], without, "no run has the closed loop's inputs"
    return prepare_loop(looped, model, mode=mode), looped, without, None


_CACHE_SIZE = 8
_cache: OrderedDict[tuple, tuple[tuple[Run, ...], LoopEvaluation]] = OrderedDict()
_cache_lock = threading.Lock()


def _cache_key(model: HitchModel, theta: np.ndarray, runs: Sequence[Run], mode: str) -> tuple:
    options = json.dumps(json_safe(model.options()), sort_keys=True)
    return (model.name, options, np.asarray(theta, dtype=np.float64).tobytes(), mode,
            tuple(id(r) for r in runs))


def _copy(ev: LoopEvaluation) -> LoopEvaluation:
    """A copy whose dicts a caller may change (the trajectories are shared, read-only)."""
    return replace(ev, per_run={k: None if v is None else dict(v) for k, v in ev.per_run.items()},
                   without_inputs=dict(ev.without_inputs),
                   summary=None if ev.summary is None else dict(ev.summary))


def evaluate_closed_loop(model: HitchModel, theta: np.ndarray, runs: Sequence[Run], *,
                         mode: str = "tyre-forces", prepared: tuple | None = None,
                         remember: bool = True) -> LoopEvaluation:
    """The closed loop of ``theta`` (``(n_params,)``, model order) on ``runs``, scored.

    Parameters
    ----------
    model, theta
        The fitted model and its coefficients.
    runs
        The load case's runs; those without the loop's inputs are listed, not looped.
    mode
        The loop's input mode (:data:`model.closed_loop.MODES`).
    prepared
        What :func:`loop_inputs` returned for these runs, to read them once.
    remember
        Keep the result for a later call with the same model, coefficients, mode and run
        objects (the last few are kept in this process): a report's plots loop the fitted
        coefficients again on the same runs (:mod:`optim.plots`), and a loop at 1 kHz is worth
        not running twice. An entry holds its runs, so it matches only those very objects.

    Returns
    -------
    LoopEvaluation
        Never raises for a model or run the loop cannot take: ``available`` is then False with
        the reason.
    """
    runs = list(runs)
    key = _cache_key(model, theta, runs, mode)
    with _cache_lock:
        hit = _cache.get(key)
        if hit is not None and all(a is b for a, b in zip(hit[0], runs, strict=True)):
            _cache.move_to_end(key)
            return _copy(hit[1])
    ev = _evaluate(model, theta, runs, mode=mode, prepared=prepared)
    if not remember:
        return ev
    with _cache_lock:
        _cache[key] = (tuple(runs), ev)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return _copy(ev)


def _evaluate(model: HitchModel, theta: np.ndarray, runs: Sequence[Run], *,
              mode: str = "tyre-forces", prepared: tuple | None = None) -> LoopEvaluation:
    """:func:`evaluate_closed_loop` without the cache."""
    runs = list(runs)
    inputs, looped, without, reason = prepared if prepared is not None else loop_inputs(
        model, runs, mode=mode)
    if inputs is None:
        return LoopEvaluation(model.name, mode, False, reason, {r.name: None for r in runs},
                              without)
    theta = np.asarray(theta, dtype=np.float64).reshape(1, -1)
    result = simulate_loop(inputs, model, theta)
    scores = closed_loop_metrics(result, [r.brake_onset_s for r in looped])[0]
    by_name = {}
    for i, (run, sc) in enumerate(zip(looped, scores, strict=True)):
        by_name[run.name] = sc if sc["stable"] else _unstable_entry(result, 0, i)
    per_run = {r.name: by_name.get(r.name) for r in runs}
    return LoopEvaluation(model.name, mode, True, None, per_run, without,
                          summarize(list(per_run.values())), result)
