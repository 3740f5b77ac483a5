"""Models defined only here fit, report and plot through the engine with no change elsewhere.

``speed-accel`` adds one linear term to Eq. 5 (``-A26 v a``); ``soft-brake`` has a nonlinear
static parameter (the brake term saturates, ``-C25 s0 tanh(S_br / s0)``, which becomes Eq. 5's
``-C25 S_br`` as ``s0 -> inf``). Each is one subclass, registered for the test and removed after.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from model.hitch import MODELS, HitchModel, Parameter, get_model, register
from model.hitch.velocity import VELOCITY_PARAMS, VELOCITY_ROLES, velocity_columns
from model.hitch_naive import naive_predict
from optim.fit import FitOptions, fit_runs
from optim.report import fit_report, write_report


class SpeedAccelModel(HitchModel):
    """Eq. 5 plus ``-A26 v a``."""

    name = "speed-accel"
    description = "thesis Eq. 5 with a speed-acceleration product term"

    def _linear_parameters(self):
        return (*VELOCITY_PARAMS, Parameter("A26", "kg s/m", "speed-acceleration coefficient"))

    def _column_roles(self):
        return VELOCITY_ROLES

    def _columns(self, signals, fz_N):
        X = velocity_columns(signals, fz_N)
        return np.column_stack([X, -signals["speed"] * signals["accel"]])


class SoftBrakeModel(HitchModel):
    """Eq. 5 with a brake term that saturates at ``C25 s0``."""

    name = "soft-brake"
    description = "thesis Eq. 5 with a saturating brake term"

    def _linear_parameters(self):
        return VELOCITY_PARAMS

    def _column_roles(self):
        return VELOCITY_ROLES

    def _static_nonlinear_parameters(self):
        return (Parameter("s0", "MPa", "brake signal at which the brake term saturates",
                          linear=False),)

    def _static_nonlinear_bounds(self, runs):
        return np.array([0.05]), np.array([5.0])

    def _nonlinear_columns(self, signals, fz_N, theta_s):
        P, n = fz_N.shape
        s0 = theta_s[:, :1]
        v = np.broadcast_to(signals["speed"], (P, n))
        return np.stack([
            -v,
            np.broadcast_to(-signals["accel"], (P, n)),
            np.broadcast_to(signals["displacement"], (P, n)),
            -fz_N,
            -s0 * np.tanh(signals["brake"][None, :] / s0),
            -np.ones((P, n)),
        ], axis=2)


TRUE = {
    "speed-accel": np.array([150.0, 1.8e4, 2.0, 0.05, 2.0e3, 300.0, 40.0]),
    "soft-brake": np.array([150.0, 1.8e4, 2.0, 0.05, 3.0e4, 300.0, 0.2]),
}
SMALL = dict(particles=24, iterations=60, restarts=2, seed=3, cross_validate=False)


@pytest.fixture
def outside_models():
    added = [c for c in (SpeedAccelModel, SoftBrakeModel) if c.name not in MODELS]
    for cls in added:
        register(cls)
    yield
    for cls in added:
        del MODELS[cls.name]


@pytest.mark.parametrize("name", ["speed-accel", "soft-brake"])
def test_model_from_a_test_file_fits_reports_and_plots(outside_models, name, made_by,
                                                       load_case_runs, tmp_path):
    model = get_model(name)
    assert model.is_linear == (name == "speed-accel")
    runs = made_by(model, TRUE[name], load_case_runs, noise_N=300.0, seed=5)
    # The plain reference comes from the class (its generic default here).
    theta = TRUE[name][None, :]
    np.testing.assert_allclose(naive_predict(model, theta, runs[0]), model.predict(theta, runs[0]),
                               rtol=1e-9, atol=1e-6)

    report = fit_runs(runs, FitOptions(model=name, compare=("velocity",), **SMALL))
    lc = report.load_cases[0]
    assert list(lc.parameters) == list(model.param_names)
    # Data made by the model: the fit explains them down to the noise, and beats Eq. 5.
    assert lc.cost_rms_N == pytest.approx(300.0, rel=0.1)
    assert report.comparison[0].cost_rms_N["velocity"] > 1.2 * lc.cost_rms_N
    if name == "speed-accel":
        assert lc.oracle_gap_pct is not None and abs(lc.oracle_gap_pct) < 0.01
        assert lc.parameters["A26"] == pytest.approx(TRUE[name][-1], rel=0.2)
    else:
        assert lc.oracle_cost_rms_N is None  # nonlinear: no least-squares oracle
        assert lc.parameters["s0"] == pytest.approx(0.2, rel=0.2)

    text = fit_report(lc, report.comparison[0])
    assert text.startswith(f"# Load case 20 t: {', '.join(lc.runs)}")
    assert all(p in text for p in model.param_names)

    written = write_report(report, runs, tmp_path)
    d = json.loads(written["report.json"].read_text())
    assert d["model"] == name and d["comparison"][0]["model_options"]["velocity"] == {
        "fz_source": "measured"}
    assert f"model '{name}'" in written["report.md"].read_text()
    for run in runs:
        assert written[f"plots/fit_{run.name}.png"].stat().st_size > 0


def test_the_registry_forgets_them_afterwards():
    assert "speed-accel" not in MODELS and "soft-brake" not in MODELS
