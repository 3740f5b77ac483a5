"""The blend in the compiled loop: the kernel evaluates the logistic weight a loop form declares
(``logistic_width_mps2``, two-mode's at any width); any other weight runs on the generic path
(static models) or is refused (a model with output dynamics), never on a wrong weight."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from model.closed_loop import _logistic_width, prepare_loop, simulate_loop
from model.hitch import get_model
from model.hitch.two_mode import TwoModeModel
from model.hitch.velocity import velocity_columns
from model.reference import simulate_braking
from model.run import build_run

SPEED_TOL_MPS = 2e-5   # the generic path's own error for a blend (test_closed_loop_fast.py)
FORCE_RTOL = 5e-5


class _AtanBlend(TwoModeModel):
    """Two-mode with an arctangent blend instead of the logistic: not what the kernel evaluates."""

    name = "atan-blend-loop-test"

    def _weight(self, a):
        return 0.5 - np.arctan(a / self.blend_width_mps2) / np.pi

    def _columns(self, signals, fz_N):
        X = velocity_columns(signals, fz_N)
        w = self._weight(signals["accel"])[:, None]
        return np.concatenate([w * X, (1.0 - w) * X], axis=1)

    def loop_form(self):
        width = self.blend_width_mps2

        def weight(a):
            return self._weight(a), -1.0 / (np.pi * width * (1.0 + (a / width) ** 2))

        return dataclasses.replace(super().loop_form(), weight=weight, logistic_width_mps2=None)


@pytest.fixture(scope="module")
def runs():
    return [build_run(r) for r in simulate_braking([(20000.0, 60.0), (20000.0, 100.0)])]


def _theta(model, runs, P=3, seed=2):
    X = np.concatenate([model.design(r) for r in runs])
    y = np.concatenate([r.hitch_fx_N for r in runs])
    scale = np.sqrt(np.mean(X**2, axis=0))
    lin = np.linalg.lstsq(X / scale, y, rcond=None)[0] / scale
    rng = np.random.default_rng(seed)
    return lin * (1.0 + 0.05 * rng.standard_normal((P, lin.size)))


@pytest.mark.parametrize("width", [0.05, 0.2, 0.5, 3.0])
def test_two_modes_declared_logistic_is_its_weight(width):
    form = TwoModeModel(blend_width_mps2=width).loop_form()
    inv_width = _logistic_width(form)
    assert inv_width == pytest.approx(1.0 / width, rel=1e-15)
    # what the kernel will evaluate is the weight the generic path evaluates, slope included
    a = np.concatenate([np.linspace(-100.0, 100.0, 401), np.array([1e-3, 0.1, 1.0, 3.0]) * width])
    w, dw = form.weight(a.copy())
    with np.errstate(over="ignore"):
        w_ref = 1.0 / (1.0 + np.exp(a * inv_width))
    np.testing.assert_allclose(w, w_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(dw, (w_ref * w_ref - w_ref) * inv_width, rtol=0,
                               atol=1e-12 * (1.0 + inv_width))
    assert _logistic_width(_AtanBlend(blend_width_mps2=width).loop_form()) is None


@pytest.mark.parametrize("width", [0.05, 0.1])
def test_another_logistic_width_in_the_kernel_equals_the_generic_path(runs, width):
    # (fitted at widths of 0.3 m/s^2 and more, these two runs give sets whose balance has no mass
    # at the first sample, on both paths: nothing to compare)
    model = TwoModeModel(blend_width_mps2=width)
    theta = _theta(model, runs)
    inp = prepare_loop(runs, model)
    fast = simulate_loop(inp, model, theta)
    generic = simulate_loop(inp, model, theta, method="generic")
    assert fast.stable.all() and generic.stable.all()
    assert np.max(np.abs(fast.speed_mps - generic.speed_mps)) <= SPEED_TOL_MPS
    fmax = np.max(np.abs(generic.hitch_fx_N))
    assert np.max(np.abs(fast.hitch_fx_N - generic.hitch_fx_N)) <= FORCE_RTOL * fmax
    # and not the default width's loop: the width matters at this tolerance
    other = get_model("two-mode")
    default = simulate_loop(prepare_loop(runs, other), other, theta)
    assert np.max(np.abs(default.hitch_fx_N - fast.hitch_fx_N)) > 100 * FORCE_RTOL * fmax


def test_another_blend_weight_runs_on_the_generic_path(runs):
    model = _AtanBlend()
    theta = _theta(model, runs)
    inp = prepare_loop(runs, model)
    fast = simulate_loop(inp, model, theta)
    generic = simulate_loop(inp, model, theta, method="generic")
    np.testing.assert_array_equal(fast.speed_mps, generic.speed_mps)
    np.testing.assert_array_equal(fast.hitch_fx_N, generic.hitch_fx_N)


def test_another_blend_weight_with_output_dynamics_is_refused(runs):
    lagged = get_model("lagged", base="two-mode")
    lagged.base = _AtanBlend()
    theta = np.zeros((1, lagged.n_params))
    theta[0, lagged.nonlinear_index[:2]] = [0.1, 0.7]
    with pytest.raises(ValueError, match="not the logistic"):
        simulate_loop(prepare_loop(runs, lagged), lagged, theta)
