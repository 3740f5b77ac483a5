"""One model across payloads: the base model's design columns doubled, the copy scaled by m2."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from model.errors import RunFormatError
from model.hitch import get_model
from model.hitch.across_payload import AcrossPayloadModel, line_names
from model.hitch.base import Parameter
from model.hitch.velocity import VelocityModel
from model.reference import simulate_braking
from model.run import build_run
from model.vehicle import DEFAULT_TRAILER_TARE_KG

SPEEDS = (60.0, 80.0, 100.0)


@pytest.fixture(scope="module")
def runs():
    raws = simulate_braking([(p, v) for p in (10000.0, 20000.0, 30000.0) for v in SPEEDS],
                            interval_s=0.05)
    return [build_run(r) for r in raws]


def test_parameters_are_an_intercept_and_a_slope_per_linear_coefficient():
    m = AcrossPayloadModel(get_model("lagged"))
    assert m.name == "lagged"
    assert m.param_names[:4] == ("A21_0", "A21_m2", "A22_0", "A22_m2")
    assert m.param_names[-2:] == ("tau", "zeta")  # the lag is shared by every payload
    units = dict(zip(m.param_names, m.param_units, strict=True))
    assert units["A21_m2"] == "N s/m/kg" and units["A22_m2"] == "1" and units["B24_m2"] == "1/kg"
    assert line_names("O_ff") == ("O_ff_0", "O_ff_m2")


def test_design_is_the_base_design_beside_m2_times_it(runs):
    base = get_model("velocity")
    m = AcrossPayloadModel(base)
    for run in runs[::4]:
        X, Xb = m.design(run), base.design(run)
        m2 = DEFAULT_TRAILER_TARE_KG + run.payload_kg
        np.testing.assert_array_equal(X[:, 0::2], Xb)
        np.testing.assert_array_equal(X[:, 1::2], m2 * Xb)


def test_prediction_is_the_base_model_at_the_coefficients_on_the_lines(runs):
    base = get_model("velocity", fz_source="load-transfer")
    m = AcrossPayloadModel(base)
    rng = np.random.default_rng(3)
    theta = rng.normal(size=m.n_params)
    theta[m.param_names.index("K2")] = 0.9
    for run in runs[::3]:
        at = m.coefficients_at(theta, m.semitrailer_mass_kg(run))
        expected = base.predict(np.array([[at[n] for n in base.param_names]]), run)[0]
        np.testing.assert_allclose(m.predict(theta[None], run)[0], expected, rtol=1e-10,
                                   atol=1e-9 * np.abs(expected).max())


def test_the_base_model_is_nested_at_zero_slopes(runs):
    base = get_model("lagged")
    m = AcrossPayloadModel(base)
    (nest,) = m.nests()
    theta_b = np.array([[1e3, 2e4, 5.0, 0.1, 50.0, 100.0, 0.2, 0.8]])
    theta = nest.embed(theta_b)
    assert all(theta[0, m.param_names.index(n)] == 0 for n in m.param_names if n.endswith("_m2"))
    for run in runs[::4]:
        np.testing.assert_allclose(m.predict(theta, run), base.predict(theta_b, run), rtol=1e-12)


def test_a_run_without_payload_is_refused_naming_why(runs):
    raw = dataclasses.replace(runs[0].raw, source="anon.csv", title="")
    anonymous = build_run(raw, name="anon")
    assert anonymous.payload_kg is None
    with pytest.raises(RunFormatError, match="needs each run's payload") as err:
        AcrossPayloadModel(get_model("velocity")).prepare(anonymous)
    assert err.value.source == "anon.csv"


class _Saturating(VelocityModel):
    """A model whose design columns depend on a nonlinear parameter (none in the catalogue)."""

    name = "saturating-test"

    def _static_nonlinear_parameters(self):
        return (Parameter("F_sat", "N", "saturation", linear=False),)


def test_a_base_with_static_nonlinear_parameters_is_refused():
    with pytest.raises(ValueError, match=r"payload_model 'linear' needs .* \['F_sat'\]"):
        AcrossPayloadModel(_Saturating())


def test_one_line_per_coefficient_predicts_payloads_between_the_fitted_ones(runs):
    # Least squares over 10/20/30 t, predictions at 15 and 25 t that were not fitted.
    m = AcrossPayloadModel(get_model("velocity"))
    X = np.vstack([m.design(r) for r in runs])
    y = np.concatenate([r.signal("hitch_fx") for r in runs])
    theta, *_ = np.linalg.lstsq(X, y, rcond=None)
    new = [build_run(r) for r in simulate_braking([(15000.0, 80.0), (25000.0, 80.0)],
                                                  interval_s=0.05)]
    for run in new:
        ref = run.signal("hitch_fx")
        err = m.predict(theta[None], run)[0] - ref
        nrmse = float(np.sqrt(np.mean(err**2)) / np.ptp(ref))
        assert nrmse < 0.08, (run.name, nrmse)
