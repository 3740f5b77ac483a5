"""Nonlinear fits right by construction, on three data sets of the reference simulator.

The nine reference runs, the same on a 3 deg grade with 2 % sensor noise, and a second vehicle
(compliant coupling, lighter trailer, 1 % noise). On each, at default settings:

- ``lagged`` ends at or below ``velocity`` (the lag at zero delay) and ``two-mode`` at or below
  ``velocity`` (equal sets), and each reports the nested optimum as a point of itself;
- the swarm alone (before the polish) is within 0.1 % of the least-squares optimum for the
  linear models;
- the lag's certificate grid finds no point below the fit.
"""

from __future__ import annotations

import numpy as np
import pytest

from model.hitch import get_model
from optim.fit import FitOptions, fit_runs

DATASETS = ("reference", "noise-grade", "second-vehicle")
REL = 1e-9  # costs are recomputed from full residuals: equal costs agree to rounding


@pytest.fixture(scope="module")
def fits(request):
    """Per data set, the report of each model at defaults (no comparison, no cross-validation)."""
    cache: dict[str, dict[str, object]] = {}

    def get(dataset: str):
        if dataset not in cache:
            runs = {"reference": "reference_runs", "noise-grade": "noisy_grade_runs",
                    "second-vehicle": "second_vehicle_runs"}[dataset]
            data = request.getfixturevalue(runs)
            cache[dataset] = {m: fit_runs(data, FitOptions(model=m, compare=(), seed=1,
                                                           cross_validate=False))
                              for m in ("velocity", "legacy", "two-mode", "lagged")}
        return cache[dataset]

    return get


@pytest.fixture(scope="session")
def reference_runs(reference_dir):
    from model.formats import expand_inputs, read_run

    return [read_run(path, **kwargs) for path, kwargs in expand_inputs([reference_dir])]


@pytest.mark.slow
@pytest.mark.parametrize("dataset", DATASETS)
def test_nested_models_are_never_worse_than_what_they_contain(fits, dataset):
    reps = fits(dataset)
    for model in ("lagged", "two-mode"):
        for v, lc in zip(reps["velocity"].load_cases, reps[model].load_cases, strict=True):
            where = (dataset, model, lc.payload_kg)
            assert lc.cost_rms_N <= v.cost_rms_N * (1 + REL), where
            (nested,) = lc.nested
            assert nested["model"] == "velocity" and nested["excluded"] is None
            # the nested optimum as a point of this model costs what the velocity fit costs
            assert nested["cost_rms_N"] == pytest.approx(v.cost_rms_N, rel=REL), where
            assert nested["cost_below_N"] >= -REL * v.cost_rms_N, where
            assert nested["parameters"] == pytest.approx(v.parameters, rel=1e-6, abs=1e-9)
            assert not any("contains" in w for w in lc.warnings), where


@pytest.mark.slow
@pytest.mark.parametrize("dataset", DATASETS)
def test_the_swarm_alone_is_within_a_tenth_of_a_percent_of_the_optimum(fits, dataset):
    reps = fits(dataset)
    for model in ("velocity", "legacy", "two-mode"):
        for lc in reps[model].load_cases:
            assert lc.pso_oracle_gap_pct < 0.1, (dataset, model, lc.payload_kg,
                                                 lc.pso_oracle_gap_pct)
            # the optimum is inside the default box, so no bound warning at defaults
            assert not any("search bound" in w for w in lc.warnings), lc.warnings
            for name, (lo, hi) in lc.bounds.items():
                assert lo < lc.oracle_parameters[name] < hi
                assert lo < 0 < hi  # still sign-free


@pytest.mark.slow
@pytest.mark.parametrize("dataset", DATASETS)
def test_the_lag_certificate_finds_no_grid_point_below_the_fit(fits, dataset):
    for lc in fits(dataset)["lagged"].load_cases:
        cert = lc.certificate
        assert cert["kind"] == "grid" and cert["parameters"] == ["tau", "zeta"]
        assert cert["n_points"] == 625 and not cert["beaten"]
        assert cert["best_cost_rms_N"] >= lc.cost_rms_N * (1 - REL)
        assert cert["cost_rms_N"] == lc.cost_rms_N
        assert "beats the fit" in cert["statement"]
        # tau = 0 is a grid point: the grid's best is at most the velocity optimum
        assert cert["best_cost_rms_N"] <= lc.nested[0]["cost_rms_N"] * (1 + REL)
        assert lc.derived["wn"]["value"] == pytest.approx(
            2 * lc.parameters["zeta"] / lc.parameters["tau"])


def test_user_bounds_bind_the_oracle_the_swarm_and_the_polish(load_case_runs):
    free = fit_runs(load_case_runs, FitOptions(compare=(), cross_validate=False)).load_cases[0]
    b24 = free.oracle_parameters["B24"]
    box = (b24 + 0.5 * abs(b24) + 0.1, b24 + abs(b24) + 0.2)  # excludes the free optimum
    lc = fit_runs(load_case_runs, FitOptions(compare=(), cross_validate=False,
                                             bounds={"B24": box})).load_cases[0]
    # the oracle is the bounded optimum: at the bound, above the free optimum
    assert lc.oracle_parameters["B24"] == pytest.approx(box[0], rel=1e-9)
    assert lc.oracle_cost_rms_N > free.oracle_cost_rms_N
    # the polish stayed inside, and reached the bounded optimum
    assert box[0] <= lc.parameters["B24"] <= box[1]
    assert abs(lc.oracle_gap_pct) < 1e-6
    assert lc.pso_oracle_gap_pct < 0.1
    assert any("your bound binds" in w for w in lc.warnings), lc.warnings
    assert lc.bounds["B24"] == list(box)


def test_a_fixed_value_that_excludes_the_nested_point_is_reported(load_case_runs):
    lc = fit_runs(load_case_runs, FitOptions(model="lagged", compare=(), cross_validate=False,
                                             fixed={"tau": 0.05}, particles=10, iterations=10,
                                             restarts=1)).load_cases[0]
    (nested,) = lc.nested
    assert nested["cost_rms_N"] is None and "tau is fixed at 0.05" in nested["excluded"]
    assert any("is not inside this fit's space" in w for w in lc.warnings)
    # one nonlinear parameter left: a one-dimensional grid
    assert lc.certificate["parameters"] == ["zeta"] and lc.certificate["n_points"] == 61


def test_more_than_two_nonlinear_parameters_are_certified_by_the_restarts(load_case_runs):
    lc = fit_runs(load_case_runs, FitOptions(model="lagged", model_options={
        "fz_source": "load-transfer"}, compare=(), cross_validate=False, particles=10,
        iterations=10, restarts=2)).load_cases[0]
    cert = lc.certificate
    assert cert["kind"] == "restarts" and cert["parameters"] == ["tau", "zeta", "K2"]
    assert cert["restart_costs"] == lc.pso.best_costs and cert["seeded_restarts"] == [0]
    assert cert["spread_cost_rms_N"] == pytest.approx(max(lc.pso.best_costs)
                                                      - min(lc.pso.best_costs))


def test_the_seeded_point_is_a_particle_of_the_first_restart():
    from optim import pso

    calls = []

    def cost(x):
        calls.append(x.copy())
        return np.sum((x - 0.3) ** 2, axis=1)

    seed = np.array([[0.3, 0.3]])
    res = pso.minimize(cost, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), particles=8,
                       iterations=5, restarts=2, seed=3, seed_points=seed)
    np.testing.assert_allclose(calls[0][0], seed[0], atol=1e-12)
    assert res.seeded_restarts == [0] and res.restart_costs[0] == pytest.approx(0.0, abs=1e-20)
    # the second restart starts from its own random swarm, as it would unseeded
    plain = pso.minimize(cost, np.array([-1.0, -1.0]), np.array([1.0, 1.0]), particles=8,
                         iterations=5, restarts=2, seed=3)
    assert res.history[1] == plain.history[1]
    # to_unit inverts to_native, in log and whitened coordinates too
    space = pso.whitened_space(np.array([-2.0, 0.1]), np.array([3.0, 20.0]),
                               np.array([[4.0]]), index=np.array([0]))
    x = np.array([[1.5, 2.0], [-0.5, 0.3]])
    np.testing.assert_allclose(space.to_native(space.to_unit(x)), x, rtol=1e-12)
    assert get_model("two-mode").nests()[0].model.name == "velocity"
