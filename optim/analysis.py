"""Load-transfer analysis of braking runs (the thesis's first objective), with or without a fit.

Per run: the semitrailer's longitudinal load transfer (thesis Eq. 1), the vertical hitch force
F_zh and the trailer axle load over time, each measured where the file has the channel and from
the load-transfer equations always (both are kept when both exist, so the equations can be
judged against the data), their extremes, and the peak |F_xh|.

Across runs: peak |F_xh| and peak |load transfer| against initial speed, one linear trend per
payload (the thesis's Figures 3.5-3.7), so the claim "hitch force grows in proportion to
velocity" is tested on the user's runs rather than asserted.

Equations (SI, x forward, z up, phi the grade, uphill positive; see docs/domain.md, "Load transfer")::

    dW_T2 = m2 (H2 - H1) K2 / (B2 + C2) * a_x2
    F_zh  = m2 g / (B2 + C2) * [B2 cos(phi) - (H2 - H1) sin(phi)] - dW_T2
    F_A3  = m2 g / (B2 + C2) * [C2 cos(phi) + (H2 - H1) sin(phi)] + dW_T2      (trailer axle, 2 F_z3)

with m2 = tare + payload (computed by :mod:`model.load_transfer`). In braking a_x2 < 0, so dW_T2 < 0: load moves from the trailer axle to
the fifth wheel. Peaks of the load transfer are reported as magnitudes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model import load_transfer as eq
from model.errors import RunFormatError
from model.run import Run
from model.units import to_si
from model.vehicle import DEFAULT_TRAILER_TARE_KG, VehicleParams, semitrailer_mass_kg

__all__ = [
    "AXLE_LOAD_CHANNELS",
    "LoadTransferAnalysis",
    "RunLoadTransfer",
    "SpeedTrend",
    "analyze_runs",
]

AXLE_LOAD_CHANNELS: tuple[tuple[str, ...], ...] = (("Fz_A3",), ("Fz_L3", "Fz_R3"))
"""Where the trailer axle load is measured: TruckSim's axle channel, else the sum of its two
wheels. Axle 3 is the semitrailer's axle of a two-axle tractor with a single-axle trailer."""

LINEAR_R2 = 0.95
"""R^2 from which a trend across speeds is called linear in the verdicts."""

INDEPENDENT_CHANGE_PCT = 2.0
"""A quantity whose trend line moves less than this (%) over the speeds tested is called
practically independent of speed, however well the line fits."""

PROPORTIONAL_TOLERANCE = 0.2
"""Elasticity within 1 +- this is called "in proportion to speed"."""

RMS_WINDOW_S = 9.0
"""The thesis's Table 3 scores F_xh by its RMS over the 9 s after brake onset."""

TREND_QUANTITIES: dict[str, str] = {
    "peak_abs_hitch_fx_N": "peak |F_xh|",
    "rms_hitch_fx_N": f"RMS F_xh over {RMS_WINDOW_S:g} s after brake onset",
    "peak_abs_load_transfer_N": "peak |load transfer|",
}
"""Quantities trended against initial speed, and how the reports name them."""


# -- results ------------------------------------------------------------------------------------

def _extremes(x: np.ndarray | None, t: np.ndarray) -> dict[str, float] | None:
    if x is None:
        return None
    i_max, i_min = int(np.argmax(x)), int(np.argmin(x))
    return {"max": float(x[i_max]), "t_max_s": float(t[i_max]),
            "min": float(x[i_min]), "t_min_s": float(t[i_min])}


def _peak_abs(x: np.ndarray | None, t: np.ndarray) -> tuple[float | None, float | None]:
    if x is None:
        return None, None
    i = int(np.argmax(np.abs(x)))
    return float(abs(x[i])), float(t[i])


@dataclass(frozen=True, eq=False)
class RunLoadTransfer:
    """Load transfer of one run.

    Attributes
    ----------
    name, payload_kg, speed_kmh
        The run and its load case (``payload_kg`` ``None`` when unknown).
    semitrailer_mass_kg
        m2 used in the equations: tare + payload, or the vehicle's ``m2_kg`` without a payload.
    accel_source
        ``"Ax_2"``-style channel name of the semitrailer's acceleration, or ``"tractor (Ax)"``
        when the file has none and the tractor's acceleration stands in.
    time_s
        Sample times (s).
    trailer_accel_mps2
        a_x2 used in Eq. 1 (m/s^2).
    load_transfer_N
        dW_T2 (N), negative in braking.
    hitch_fz_model_N, hitch_fz_measured_N
        F_zh from Eq. 2 and from the file (``None`` without the channel).
    axle_load_model_N, axle_load_measured_N
        Trailer axle load (both wheels) from Eq. 3 and from the file (``None`` without it).
    axle_load_channel
        The channel(s) the measured axle load came from, e.g. ``"Fz_A3"`` or ``"Fz_L3+Fz_R3"``.
    hitch_fx_N
        Measured F_xh (``None`` without the channel).
    static_hitch_fz_N, static_axle_load_N
        The static shares of Eq. 2-3 (N).
    rms_hitch_fx_N
        RMS of the measured F_xh over :data:`RMS_WINDOW_S` after brake onset (the whole run when
        the onset is unknown): the thesis's Table 3 reference value.
    warnings
        What the reader should know (missing channels, assumed mass).
    """

    name: str
    payload_kg: float | None
    speed_kmh: float | None
    semitrailer_mass_kg: float
    accel_source: str
    time_s: np.ndarray
    trailer_accel_mps2: np.ndarray
    load_transfer_N: np.ndarray
    hitch_fz_model_N: np.ndarray
    hitch_fz_measured_N: np.ndarray | None
    axle_load_model_N: np.ndarray
    axle_load_measured_N: np.ndarray | None
    axle_load_channel: str | None
    hitch_fx_N: np.ndarray | None
    static_hitch_fz_N: float
    static_axle_load_N: float
    rms_hitch_fx_N: float | None = None
    warnings: tuple[str, ...] = ()

    @property
    def peak_abs_load_transfer_N(self) -> float:
        return _peak_abs(self.load_transfer_N, self.time_s)[0]

    @property
    def peak_abs_hitch_fx_N(self) -> float | None:
        return _peak_abs(self.hitch_fx_N, self.time_s)[0]

    def _measured_vs_model(self, measured: np.ndarray | None, model: np.ndarray) -> dict | None:
        if measured is None:
            return None
        diff = model - measured
        return {"mean_diff_N": float(np.mean(diff)), "rms_diff_N": float(np.sqrt(np.mean(diff**2))),
                "max_abs_diff_N": float(np.max(np.abs(diff)))}

    def implied_k2(self, vehicle: VehicleParams) -> float | None:
        """K2 that best explains the measured F_zh: least squares of F_zh on [1, a_x2].

        ``None`` without a measured F_zh or when a_x2 does not vary (no braking in the run).
        """
        if self.hitch_fz_measured_N is None:
            return None
        a = self.trailer_accel_mps2
        if float(np.std(a)) < 1e-6:
            return None
        X = np.column_stack([np.ones_like(a), a])
        (_, slope), *_ = np.linalg.lstsq(X, self.hitch_fz_measured_N, rcond=None)
        per_k2 = self.semitrailer_mass_kg * (vehicle.H2_m - vehicle.H1_m) / vehicle.trailer_wheelbase_m
        return float(-slope / per_k2)

    def summary(self, vehicle: VehicleParams | None = None) -> dict[str, Any]:
        """JSON-safe peaks, extremes and measured-vs-model comparisons (no time series)."""
        t = self.time_s
        peak_dw, t_dw = _peak_abs(self.load_transfer_N, t)
        peak_fx, t_fx = _peak_abs(self.hitch_fx_N, t)
        return {
            "name": self.name,
            "payload_kg": self.payload_kg,
            "speed_kmh": self.speed_kmh,
            "semitrailer_mass_kg": self.semitrailer_mass_kg,
            "accel_source": self.accel_source,
            "n_samples": int(t.shape[0]),
            "peak_abs_load_transfer_N": peak_dw,
            "t_peak_load_transfer_s": t_dw,
            "peak_abs_hitch_fx_N": peak_fx,
            "t_peak_hitch_fx_s": t_fx,
            "rms_hitch_fx_N": self.rms_hitch_fx_N,
            "static_hitch_fz_N": self.static_hitch_fz_N,
            "static_axle_load_N": self.static_axle_load_N,
            "hitch_fz_model_N": _extremes(self.hitch_fz_model_N, t),
            "hitch_fz_measured_N": _extremes(self.hitch_fz_measured_N, t),
            "axle_load_model_N": _extremes(self.axle_load_model_N, t),
            "axle_load_measured_N": _extremes(self.axle_load_measured_N, t),
            "axle_load_channel": self.axle_load_channel,
            "hitch_fz_model_vs_measured": self._measured_vs_model(self.hitch_fz_measured_N,
                                                                  self.hitch_fz_model_N),
            "axle_load_model_vs_measured": self._measured_vs_model(self.axle_load_measured_N,
                                                                   self.axle_load_model_N),
            "implied_K2": None if vehicle is None else self.implied_k2(vehicle),
            "warnings": list(self.warnings),
        }

    def series(self) -> dict[str, list[float] | None]:
        """The time series as JSON-safe lists (for charts)."""
        def lst(x):
            return None if x is None else [float(v) for v in x]
        return {
            "time_s": lst(self.time_s),
            "trailer_accel_mps2": lst(self.trailer_accel_mps2),
            "load_transfer_N": lst(self.load_transfer_N),
            "hitch_fz_model_N": lst(self.hitch_fz_model_N),
            "hitch_fz_measured_N": lst(self.hitch_fz_measured_N),
            "axle_load_model_N": lst(self.axle_load_model_N),
            "axle_load_measured_N": lst(self.axle_load_measured_N),
            "hitch_fx_N": lst(self.hitch_fx_N),
        }


@dataclass(frozen=True)
class SpeedTrend:
    """A least-squares line ``value = slope * speed + intercept`` across the runs of one payload.

    "Grows in proportion to velocity" is a claim about the *size* of the change, not only about
    the fit of a line: a value can lie perfectly on a line and barely move. So besides R^2 the
    trend reports how much the line changes over the speeds tested and its elasticity
    ``d ln(value) / d ln(speed)`` at the mean (1: in proportion, 0: independent of speed).

    Attributes
    ----------
    payload_kg
        The load case (``None``: runs without a payload, trended together).
    quantity
        Key of :data:`TREND_QUANTITIES`.
    runs, speeds_kmh, values
        The points, sorted by speed.
    slope_per_kmh, intercept, r2
        The line (value units per km/h, value units, 1); ``None`` with fewer than two distinct
        speeds, ``r2`` ``None`` also when the values do not vary.
    """

    payload_kg: float | None
    quantity: str
    runs: tuple[str, ...]
    speeds_kmh: tuple[float, ...]
    values: tuple[float, ...]
    slope_per_kmh: float | None
    intercept: float | None
    r2: float | None

    @property
    def n(self) -> int:
        return len(self.runs)

    def _line(self, speed_kmh: float) -> float:
        return self.slope_per_kmh * speed_kmh + self.intercept

    @property
    def change_pct(self) -> float | None:
        """Change of the line from the lowest to the highest speed, % of its value at the lowest."""
        if self.slope_per_kmh is None:
            return None
        lo, hi = min(self.speeds_kmh), max(self.speeds_kmh)
        base = self._line(lo)
        return None if base == 0 else (self._line(hi) - base) / abs(base) * 100.0

    @property
    def proportional_change_pct(self) -> float | None:
        """The change ``change_pct`` would be if the value were proportional to speed."""
        if self.slope_per_kmh is None:
            return None
        lo, hi = min(self.speeds_kmh), max(self.speeds_kmh)
        return None if lo <= 0 else (hi - lo) / lo * 100.0

    @property
    def elasticity(self) -> float | None:
        """``slope * mean(speed) / line(mean(speed))``: 1 in proportion, 0 independent of speed."""
        if self.slope_per_kmh is None:
            return None
        mean_speed = float(np.mean(self.speeds_kmh))
        at_mean = self._line(mean_speed)
        return None if at_mean == 0 else self.slope_per_kmh * mean_speed / at_mean

    @property
    def verdict(self) -> str:
        """One plain-language sentence on whether the quantity grows in proportion to speed."""
        label = TREND_QUANTITIES.get(self.quantity, self.quantity)
        if self.slope_per_kmh is None:
            return f"{label}: fewer than two distinct speeds, no trend can be fitted."
        if self.r2 is None:
            return f"{label} is the same at every speed."
        lo, hi = min(self.speeds_kmh), max(self.speeds_kmh)
        change, prop, e = self.change_pct, self.proportional_change_pct, self.elasticity
        span = f"from {lo:g} to {hi:g} km/h"
        moved = (f"{change:+.3g} % {span}" if change is not None
                 else f"{self.slope_per_kmh / 1e3:+.3g} kN per km/h {span}")
        prop_text = f"; in proportion to speed would be {prop:+.3g} %" if prop is not None else ""
        e_text = f", elasticity {e:.2f}" if e is not None else ""
        if len(set(self.speeds_kmh)) == 2:
            return (f"{label} changes {moved}{prop_text}{e_text}; two speeds always fit a line "
                    "exactly, so linearity is not tested.")
        if change is not None and abs(change) < INDEPENDENT_CHANGE_PCT:
            return (f"{label} is practically independent of speed: {moved}{prop_text} "
                    f"(R^2 = {self.r2:.3f}{e_text}).")
        if self.r2 < LINEAR_R2:
            return f"{label} is not linear in speed (R^2 = {self.r2:.3f}): {moved}{prop_text}."
        if self.slope_per_kmh < 0:
            return f"{label} falls with speed: {moved} (R^2 = {self.r2:.3f}{e_text})."
        if e is not None and abs(e - 1.0) <= PROPORTIONAL_TOLERANCE:
            return (f"{label} grows in proportion to speed: {moved}{prop_text} "
                    f"(R^2 = {self.r2:.3f}{e_text}).")
        how = "less" if e is None or e < 1.0 else "more"
        return (f"{label} grows linearly with speed but {how} than in proportion: "
                f"{moved}{prop_text} (R^2 = {self.r2:.3f}{e_text}).")

    def to_dict(self) -> dict[str, Any]:
        return {
            "payload_kg": self.payload_kg,
            "quantity": self.quantity,
            "runs": list(self.runs),
            "speeds_kmh": list(self.speeds_kmh),
            "values": list(self.values),
            "n": self.n,
            "slope_per_kmh": self.slope_per_kmh,
            "intercept": self.intercept,
            "r2": self.r2,
            "change_pct": self.change_pct,
            "proportional_change_pct": self.proportional_change_pct,
            "elasticity": self.elasticity,
            "verdict": self.verdict,
        }


def _fit_trend(payload_kg, quantity, points: list[tuple[float, float, str]]) -> SpeedTrend:
    points = sorted(points)
    x = np.array([p[0] for p in points], dtype=float)
    y = np.array([p[1] for p in points], dtype=float)
    slope = intercept = r2 = None
    if np.unique(x).size >= 2:
        slope_f, intercept_f = np.polyfit(x, y, 1)
        slope, intercept = float(slope_f), float(intercept_f)
        if abs(slope) * float(np.ptp(x)) <= 1e-9 * float(np.max(np.abs(y))):
            slope, intercept = 0.0, float(y.mean())  # rounding noise of a flat line
        ss_tot = float(np.sum((y - y.mean()) ** 2))
        if ss_tot > 1e-12 * max(1.0, float(np.sum(y**2))):
            r2 = 1.0 - float(np.sum((y - (slope * x + intercept)) ** 2)) / ss_tot
    return SpeedTrend(
        payload_kg=payload_kg, quantity=quantity,
        runs=tuple(p[2] for p in points), speeds_kmh=tuple(float(v) for v in x),
        values=tuple(float(v) for v in y),
        slope_per_kmh=slope, intercept=intercept, r2=r2,
    )


@dataclass(frozen=True, eq=False)
class LoadTransferAnalysis:
    """Load transfer of a set of runs and its trends against speed.

    Attributes
    ----------
    runs
        One :class:`RunLoadTransfer` per run, in input order.
    trends
        One :class:`SpeedTrend` per payload and quantity of :data:`TREND_QUANTITIES`, payloads
        ascending.
    vehicle
        The vehicle parameters used (geometry, K2; m2 comes from each run's payload).
    tare_kg, grade_deg
        Semitrailer tare and road grade assumed.
    warnings
        Across-run remarks (runs left out of trends and why).
    """

    runs: list[RunLoadTransfer]
    trends: list[SpeedTrend]
    vehicle: VehicleParams
    tare_kg: float
    grade_deg: float
    warnings: list[str] = field(default_factory=list)

    def run(self, name: str) -> RunLoadTransfer:
        for r in self.runs:
            if r.name == name:
                return r
        raise KeyError(name)

    def trend(self, payload_kg: float | None, quantity: str) -> SpeedTrend:
        for t in self.trends:
            if t.payload_kg == payload_kg and t.quantity == quantity:
                return t
        raise KeyError((payload_kg, quantity))

    @property
    def payloads_kg(self) -> list[float | None]:
        seen: list[float | None] = []
        for t in self.trends:
            if t.payload_kg not in seen:
                seen.append(t.payload_kg)
        return seen

    def to_dict(self, *, series: bool = False) -> dict[str, Any]:
        """JSON-safe summary; ``series=True`` adds every run's time series (large at 1 kHz)."""
        out_runs = []
        for r in self.runs:
            d = r.summary(self.vehicle)
            if series:
                d["series"] = r.series()
            out_runs.append(d)
        v = self.vehicle
        return {
            "equations": {
                "load_transfer": "dW_T2 = m2 (H2 - H1) K2 / (B2 + C2) * a_x2",
                "hitch_fz": "F_zh = m2 g / (B2 + C2) * [B2 cos(phi) - (H2 - H1) sin(phi)] - dW_T2",
                "axle_load": "F_A3 = m2 g / (B2 + C2) * [C2 cos(phi) + (H2 - H1) sin(phi)] + dW_T2",
            },
            "vehicle": {"H1_m": v.H1_m, "H2_m": v.H2_m, "B2_m": v.B2_m, "C2_m": v.C2_m, "K2": v.K2},
            "tare_kg": self.tare_kg,
            "grade_deg": self.grade_deg,
            "runs": out_runs,
            "trends": [t.to_dict() for t in self.trends],
            "warnings": list(self.warnings),
        }


# -- analysis -----------------------------------------------------------------------------------

def _measured_axle_load(run: Run) -> tuple[np.ndarray | None, str | None]:
    raw = run.raw
    for group in AXLE_LOAD_CHANNELS:
        cols = [raw.column(name) for name in group]
        if any(c is None for c in cols):
            continue
        total = np.zeros(run.n_samples)
        for c in cols:
            total = total + to_si(raw.data[:, c], raw.units[c] or "N", "force",
                                  source=raw.source, channel=raw.names[c])
        if not np.all(np.isfinite(total)):
            bad = int(np.flatnonzero(~np.isfinite(total))[0])
            raise RunFormatError(f"NaN or inf at t = {run.time_s[bad]:g} s in the trailer axle load",
                                 source=raw.source, location=f"channel {'+'.join(group)}, sample {bad}")
        return total, "+".join(raw.names[c] for c in cols)
    return None, None


def analyze_run(
    run: Run,
    vehicle: VehicleParams | None = None,
    *,
    tare_kg: float = DEFAULT_TRAILER_TARE_KG,
    grade_deg: float = 0.0,
) -> RunLoadTransfer:
    """Load transfer of one run (see the module docstring for the equations).

    Raises
    ------
    RunFormatError
        When the run has neither a semitrailer acceleration (``Ax_2``) nor a tractor
        acceleration or speed to stand in for it.
    """
    vehicle = vehicle or VehicleParams()
    warnings: list[str] = []
    if run.trailer_accel_mps2 is not None:
        ax2 = run.trailer_accel_mps2
        accel_source = run.channels.get("trailer_accel", "Ax_2")
    else:
        ax2 = run.signal("accel")
        accel_source = f"tractor ({run.channels.get('accel', 'differentiated speed')})"
        warnings.append("no semitrailer acceleration (Ax_2) in the file: the tractor's "
                        "acceleration stands in for a_x2")
    if run.payload_kg is not None:
        m2 = semitrailer_mass_kg(run.payload_kg, tare_kg)
    else:
        m2 = vehicle.m2_kg
        warnings.append(f"no payload known: semitrailer mass m2 = {m2:g} kg (the vehicle's m2) "
                        "assumed")
    case = vehicle.with_semitrailer_mass(m2)
    grade_rad = math.radians(grade_deg)
    dw = eq.load_transfer_N(case, ax2)
    hitch_fz = eq.hitch_fz_N(case, ax2, grade_rad)
    axle = eq.trailer_axle_fz_N(case, ax2, grade_rad)
    static_fz = float(eq.static_hitch_fz_N(case, grade_rad))
    static_axle = float(eq.trailer_axle_fz_N(case, 0.0, grade_rad))
    axle_measured, axle_channel = _measured_axle_load(run)
    if run.hitch_fz_N is None:
        warnings.append("no vertical hitch force (Fz_H) in the file: F_zh from the equations only")
    if axle_measured is None:
        warnings.append("no trailer axle load (Fz_A3) in the file: axle load from the equations only")
    rms_fx = None
    if run.hitch_fx_N is not None:
        window = run.window(0.0, RMS_WINDOW_S) if run.brake_onset_s is not None else slice(None)
        rms_fx = float(np.sqrt(np.mean(run.hitch_fx_N[window] ** 2)))
    return RunLoadTransfer(
        name=run.name,
        payload_kg=run.payload_kg,
        speed_kmh=run.speed_kmh,
        semitrailer_mass_kg=m2,
        accel_source=accel_source,
        time_s=run.time_s,
        trailer_accel_mps2=ax2,
        load_transfer_N=dw,
        hitch_fz_model_N=hitch_fz,
        hitch_fz_measured_N=run.hitch_fz_N,
        axle_load_model_N=axle,
        axle_load_measured_N=axle_measured,
        axle_load_channel=axle_channel,
        hitch_fx_N=run.hitch_fx_N,
        static_hitch_fz_N=static_fz,
        static_axle_load_N=static_axle,
        rms_hitch_fx_N=rms_fx,
        warnings=tuple(warnings),
    )


def _payload_key(p: float | None) -> tuple[int, float]:
    return (1, 0.0) if p is None else (0, float(p))


def analyze_runs(
    runs: Sequence[Run],
    vehicle: VehicleParams | None = None,
    *,
    tare_kg: float = DEFAULT_TRAILER_TARE_KG,
    grade_deg: float = 0.0,
) -> LoadTransferAnalysis:
    """Load transfer of every run and the trends of peak |F_xh| and peak |dW_T2| against speed.

    Parameters
    ----------
    runs
        Any runs; payload and speed are optional (without a payload the vehicle's ``m2_kg`` is
        assumed; without a speed a run is left out of the trends).
    vehicle
        Geometry and K2; default the thesis's Table 1.
    tare_kg
        Semitrailer tare: m2 = tare + payload.
    grade_deg
        Road grade (uphill positive) for the static loads.

    Returns
    -------
    LoadTransferAnalysis
    """
    if not runs:
        raise ValueError("no runs to analyse")
    vehicle = vehicle or VehicleParams()
    per_run = [analyze_run(r, vehicle, tare_kg=tare_kg, grade_deg=grade_deg) for r in runs]
    warnings: list[str] = []
    groups: dict[float | None, list[RunLoadTransfer]] = {}
    for r in per_run:
        if r.speed_kmh is None:
            warnings.append(f"{r.name}: no initial speed known, left out of the trends against speed")
            continue
        groups.setdefault(r.payload_kg, []).append(r)
    trends: list[SpeedTrend] = []
    for payload in sorted(groups, key=_payload_key):
        members = groups[payload]
        for quantity in TREND_QUANTITIES:
            points = [(r.speed_kmh, getattr(r, quantity), r.name) for r in members
                      if getattr(r, quantity) is not None]
            if quantity == "peak_abs_hitch_fx_N" and len(points) < len(members):  # once
                missing = [r.name for r in members if r.hitch_fx_N is None]
                warnings.append(f"no F_xh (Fx_H) in {', '.join(missing)}: left out of the peak "
                                "|F_xh| trend")
            if points:
                trends.append(_fit_trend(payload, quantity, points))
    return LoadTransferAnalysis(runs=per_run, trends=trends, vehicle=vehicle, tare_kg=float(tare_kg),
                                grade_deg=float(grade_deg), warnings=warnings)
