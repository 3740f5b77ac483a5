"""Property test of the fitting engine: random finite, plausible runs and random options either fit
(finite costs) or raise FitInputError, never anything else.

Runs are built through :func:`model.run.run_from_arrays`, so they pass the read-time checks an
upload passes (finite values within docs/limits.md); they are tiny (few samples, particles,
iterations) so that each example takes milliseconds. Example counts come from the hypothesis
profile (tests/conftest.py).
"""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from model.errors import RunFormatError
from model.hitch import MODELS, get_model
from model.plausibility import LIMITS
from model.run import Run, run_from_arrays
from optim.fit import FitInputError, FitOptions, fit_runs
from optim.options import FitRequestError

_MODELS = sorted(MODELS)


def _signal(n: int, limit: float, scale: float) -> st.SearchStrategy[np.ndarray]:
    # a typical level, a linear drift and noise, each of random size; clipped to the read limit
    return st.tuples(st.floats(-scale, scale), st.floats(-scale, scale),
                     st.floats(0, scale), st.integers(0, 2**32 - 1)).map(
        lambda p: np.clip(p[0] + p[1] * np.linspace(0, 1, n)
                          + p[2] * np.random.default_rng(p[3]).standard_normal(n), -limit, limit))


@st.composite
def plausible_runs(draw: st.DrawFn, name: str) -> Run:
    """A run with every channel the models read, finite and within the read-time limits."""
    n = draw(st.integers(10, 24))
    dt = draw(st.sampled_from([0.001, 0.01, 0.025, 0.1]))
    big = draw(st.booleans())  # now and then values near the limits, not only the usual sizes
    chan = {
        "Vx": draw(_signal(n, LIMITS["speed"] * 3.6 * 0.99, 500.0 if big else 100.0)),  # km/h
        "Ax": draw(_signal(n, 0.2, 0.2)),  # g; small: a larger one with speed that barely moves
        "Fx_H": draw(_signal(n, LIMITS["hitch_fx"], 1e8 if big else 1e5)),
        "Fz_H": draw(_signal(n, LIMITS["hitch_fz"], 1e8 if big else 1e5)),
        "Pbk_Con": np.abs(draw(_signal(n, LIMITS["brake"], 1000.0 if big else 1.0))),
    }
    payload = draw(st.sampled_from([10000.0, 20000.0]))
    speed = draw(st.sampled_from([60.0, 80.0]))
    try:
        return run_from_arrays(name, np.arange(n) * dt, chan, payload_kg=payload, speed_kmh=speed)
    except RunFormatError:
        assume(False)  # the derivative of a jumpy speed can be refused at read: not the engine's
        raise


_LAG_DOMAIN = {"tau": 0.0, "zeta": 0.0}
_MAGNITUDE = st.one_of(st.floats(-1e3, 1e3), st.sampled_from([0.0, 1e-300, -1e-300, 1e12, -1e12,
                                                              1e150, -1e150, 1e300, -1e300]))


@st.composite
def options(draw: st.DrawFn, run_names: list[str], extreme: bool) -> FitOptions:
    model = draw(st.sampled_from(_MODELS))
    params = get_model(model).param_names
    bounds: dict[str, tuple[float, float]] = {}
    fixed: dict[str, float] = {}
    weights: dict[str, float] = {}
    for p in draw(st.lists(st.sampled_from(params), max_size=3, unique=True)):
        magnitude = _MAGNITUDE if extreme else st.floats(-1e3, 1e3)
        if p in _LAG_DOMAIN and not extreme:
            # tau >= 0 and zeta > 0 are not checked as inputs (see the xfail tests below)
            magnitude = st.floats(_LAG_DOMAIN[p], 1e3, exclude_min=p == "zeta")
        if draw(st.booleans()):
            lo, hi = draw(magnitude), draw(magnitude)
            bounds[p] = (min(lo, hi), max(lo, hi) + (1.0 if lo == hi else 0.0))
        else:
            fixed[p] = draw(magnitude)
    weight = (st.sampled_from([0.0, 1e-300, 1e-12, 1e12, 1e300]) if extreme
              else st.floats(0.1, 10.0))
    for r in draw(st.lists(st.sampled_from(run_names), max_size=2, unique=True)):
        weights[r] = draw(weight)
    window = draw(st.one_of(st.none(), st.tuples(st.floats(-1.0, 0.5), st.floats(0.6, 3.0))))
    return FitOptions(
        model=model, compare=draw(st.sampled_from([(), ("legacy",)])),
        particles=draw(st.integers(2, 6)), iterations=draw(st.integers(1, 4)),
        restarts=draw(st.integers(1, 2)), seed=draw(st.integers(0, 3)), window_s=window,
        bounds=bounds, fixed=fixed, weights=weights, single_group=draw(st.booleans()),
        cross_validate=draw(st.booleans()), polish=draw(st.booleans()),
        method=draw(st.sampled_from(["auto", "full", "separable"])),
        search_space=draw(st.sampled_from(["whitened", "box"])), stall_iterations=2,
    )


def _fit_or_input_error(runs: list[Run], opts: FitOptions) -> None:
    try:
        with warnings.catch_warnings():
            # the service runs without warnings as errors: a RuntimeWarning (a zero variance in the
            # correlation, an overflow inside scipy's trust region) is not what it answers; what
            # it answers is the report, whose costs must be finite and which must be JSON
            warnings.simplefilter("ignore", RuntimeWarning)
            report = fit_runs(runs, opts)
    except FitInputError:
        return
    for lc in report.load_cases:
        assert math.isfinite(lc.cost_rms_N), (lc.cost_rms_N, opts)
    json.dumps(report.to_dict(), allow_nan=False)


@st.composite
def cases(draw: st.DrawFn, extreme: bool) -> tuple[list[Run], FitOptions]:
    names = ["BR10060", "BR10080", "BR20060"][: draw(st.integers(1, 3))]
    runs = [draw(plausible_runs(n)) for n in names]
    return runs, draw(options(names, extreme))


@given(case=cases(extreme=False))
def test_plausible_runs_and_options_fit_or_raise_fit_input_error(case):
    _fit_or_input_error(*case)


@given(case=cases(extreme=True))
def test_extreme_but_finite_options_fit_or_raise_fit_input_error(case):
    _fit_or_input_error(*case)


# --- what the properties found, as fixed inputs: each is now refused before the fit by
# optim.options.check, naming the field (it ended in NaN costs, LinAlgError or a kernel ValueError)


@pytest.fixture(scope="module")
def two_runs(braking_runs) -> list[Run]:
    return braking_runs(payloads_kg=(10000.0,), speeds_kmh=(60.0, 80.0), rate_hz=20.0)


def _quick(**kw) -> FitOptions:
    return FitOptions(**{"compare": (), "cross_validate": False, "particles": 4, "iterations": 2,
                         "restarts": 1, **kw})



# magnitudes: finite but absurd options, refused by optim.options.check (docs/limits.md)
ABSURD = {
    # the lag's domain: tau >= 0 and zeta > 0 (model.hitch.Parameter.domain); the kernel raised
    # a ValueError for these before options.check knew the domain
    "fixed tau < 0": (_quick(model="lagged", fixed={"tau": -0.5}), "fixed"),
    "fixed zeta < 0": (_quick(model="lagged", fixed={"zeta": -378.29}), "fixed"),
    "bounds of zeta all negative": (_quick(model="lagged", bounds={"zeta": (-2.0, -1e-83)},
                                           method="full", search_space="box"), "bounds"),
    "bounds of zeta from 0": (_quick(model="lagged", bounds={"zeta": (0.0, 1.0)}), "bounds"),
    "weight 1e300": (_quick(model="lagged", weights={"BR10060": 1e300}, method="full"), "weights"),
    "weight 1e-12": (_quick(weights={"BR10060": 1e-12}), "weights"),
    "fixed A21 -1e300": (_quick(model="lagged", fixed={"A21": -1e300},
                                bounds={"A23": (0.0, 1e150)}, method="full"), "bounds"),
    "bound A23 up to 1e150": (_quick(bounds={"A23": (0.0, 1e150)}), "bounds"),
    "fixed B24 -1e300 with weights 1e300 and 1e-12": (_quick(
        model="lagged", fixed={"B24": -1e300}, weights={"BR10060": 1e300, "BR10080": 1e-12},
        search_space="box"), "weights"),
}


@pytest.mark.parametrize("case", sorted(ABSURD))
def test_absurd_magnitudes_are_refused_naming_the_field(two_runs, case):
    options, field = ABSURD[case]
    with pytest.raises(FitRequestError) as info:
        fit_runs(two_runs, options)
    assert info.value.field == field
    message = str(info.value)
    assert "docs/limits.md" in message or "is defined for" in message, message
