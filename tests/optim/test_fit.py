"""fit_runs end to end on runs in memory: grouping, errors, report, oracle, known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from model.errors import RunFormatError
from model.hitch import get_model
from optim.fit import FitCancelled, FitInputError, FitOptions, fit_runs, group_by_payload
from optim.result import FitReport

QUICK = FitOptions(compare=(), cross_validate=False)

LOAD_CASE_KEYS = {
    "payload_kg", "runs", "model", "parameters", "std_errors", "correlation", "cost_rms_N",
    "oracle_cost_rms_N", "pso", "warnings", "cross_validation", "per_run",
}
PSO_KEYS = {"particles", "iterations_run", "restarts", "seed", "best_costs", "history"}
PER_RUN_KEYS = {"name", "speed_kmh", "rms_model_N", "rms_reference_N", "rms_error_pct", "rmse_N",
                "nrmse_pct", "r2", "max_abs_error_N"}
TOP_KEYS = {"model", "settings", "load_cases", "comparison", "version", "software", "input_sha256"}


@pytest.fixture(scope="module")
def nine_report(nine_runs) -> FitReport:
    return fit_runs(nine_runs)


# -- grouping and bad requests --------------------------------------------------------------


def test_one_fit_per_payload_all_speeds_together(nine_report, nine_runs):
    assert [lc.payload_kg for lc in nine_report.load_cases] == [10000.0, 20000.0, 30000.0]
    for lc in nine_report.load_cases:
        assert lc.runs == [r.name for r in nine_runs if r.payload_kg == lc.payload_kg]
        assert [p.speed_kmh for p in lc.per_run] == [60.0, 80.0, 100.0]
    groups = group_by_payload(list(reversed(nine_runs)))
    assert [g[0] for g in groups] == [10000.0, 20000.0, 30000.0]


def test_a_run_without_payload_says_how_to_give_one(load_case_runs):
    anonymous = load_case_runs[0].replace(payload_kg=None, name="mystery")
    with pytest.raises(FitInputError, match=r"'mystery'.*payload.*BRmmsss.*manifest\.json.*single_group"):
        fit_runs([anonymous, *load_case_runs[1:]], QUICK)
    rep = fit_runs([anonymous, *load_case_runs[1:]], FitOptions(compare=(), cross_validate=False,
                                                               single_group=True))
    assert len(rep.load_cases) == 1 and rep.load_cases[0].payload_kg is None
    assert len(rep.load_cases[0].runs) == 3


@pytest.mark.parametrize("options,match", [
    (FitOptions(model="quadratic"), "unknown hitch model 'quadratic'; known:.*velocity"),
    (FitOptions(compare=("nonsense",)), "nonsense"),
    (FitOptions(bounds={"A99": (0.0, 1.0)}), "bounds name unknown parameter.*A99.*A21"),
    (FitOptions(fixed={"K2": 1.0}), "fixed name unknown parameter.*K2"),
    (FitOptions(bounds={"A21": (1.0, -1.0)}), "bounds of A21"),
    (FitOptions(weights={"BR99999": 1.0}), "weights name unknown run.*BR99999"),
    (FitOptions(weights={"BR20060": -1.0}), "weight of run 'BR20060'"),
    (FitOptions(window_s=(5.0, 1.0)), "window_s stop"),
    (FitOptions(window_s=(100.0, 200.0)), "window"),
    (FitOptions(particles=1), "particles"),
    (FitOptions(method="newton"), "method"),
    (FitOptions(model_options={"fz_source": "psychic"}), "fz_source"),
    (FitOptions(fixed=dict.fromkeys(("A21", "A22", "A23", "B24", "C25", "O_ff"), 0.0)), "nothing left"),
])
def test_bad_requests_are_fit_input_errors(load_case_runs, options, match):
    with pytest.raises(FitInputError, match=match):
        fit_runs(load_case_runs, options)


def test_duplicate_names_and_no_runs(load_case_runs):
    with pytest.raises(FitInputError, match="no runs"):
        fit_runs([], QUICK)
    with pytest.raises(FitInputError, match="BR20060"):
        fit_runs([load_case_runs[0], load_case_runs[0]], QUICK)


def test_missing_channel_names_it(load_case_runs):
    no_fz = [r.replace(hitch_fz_N=None) for r in load_case_runs]
    with pytest.raises(RunFormatError, match="Fz_H"):
        fit_runs(no_fz, QUICK)
    # The load-transfer F_zh does not need the channel.
    rep = fit_runs(no_fz, FitOptions(compare=(), cross_validate=False,
                                     model_options={"fz_source": "load-transfer"}))
    assert "K2" in rep.load_cases[0].parameters


# -- the report -----------------------------------------------------------------------------


def test_report_has_the_keys_of_issue_4_and_is_json(nine_report):
    d = nine_report.to_dict()
    assert set(d) >= TOP_KEYS
    text = json.dumps(d, allow_nan=False)
    for lc in d["load_cases"]:
        assert set(lc) >= LOAD_CASE_KEYS
        assert set(lc["pso"]) >= PSO_KEYS
        assert len(lc["pso"]["best_costs"]) == 3 and len(lc["pso"]["history"]) == 3
        assert all(set(p) >= PER_RUN_KEYS for p in lc["per_run"])
        assert all({"held_out", "nrmse_pct"} <= set(f) for f in lc["cross_validation"])
        assert set(lc["parameters"]) == {"A21", "A22", "A23", "B24", "C25", "O_ff"}
        assert set(lc["correlation"]) == set(lc["parameters"])
    assert d["input_sha256"].keys() == {r["name"] for r in d["inputs"]}
    assert d["software"]["pyswarms"] == "1.3.0"
    back = FitReport.from_dict(json.loads(text))
    assert back.to_dict() == d


def test_pso_reaches_the_oracle_within_0_1_percent(nine_report):
    for lc in nine_report.load_cases:
        assert lc.oracle_cost_rms_N is not None
        assert lc.pso_oracle_gap_pct < 0.1, lc.pso_oracle_gap_pct
        assert lc.cost_rms_N <= lc.oracle_cost_rms_N * (1 + 1e-9)
        assert lc.oracle_gap_pct == pytest.approx(0.0, abs=1e-6)
        for name, value in lc.oracle_parameters.items():
            assert lc.parameters[name] == pytest.approx(value, rel=1e-5, abs=1e-6 * (lc.std_errors[name] or 1))


def test_cost_is_the_rms_of_the_per_run_residuals(nine_report):
    for lc in nine_report.load_cases:
        n = np.array([p.n_samples for p in lc.per_run])
        rmse = np.array([p.rmse_N for p in lc.per_run])
        assert lc.cost_rms_N == pytest.approx(math.sqrt(np.sum(n * rmse**2) / np.sum(n)), rel=1e-9)
        assert lc.n_samples == n.sum()


def test_comparison_shows_what_the_velocity_term_buys(nine_report):
    """The synthetic F_xh has a speed-dependent part: legacy cannot follow it."""
    for lc, cmp in zip(nine_report.load_cases, nine_report.comparison, strict=True):
        assert cmp.payload_kg == lc.payload_kg
        assert cmp.cost_rms_N["velocity"] == lc.cost_rms_N
        assert cmp.cost_rms_N["legacy"] > lc.cost_rms_N  # nested model: never better
        assert cmp.improvement_pct["legacy"] == pytest.approx(
            (cmp.cost_rms_N["legacy"] - lc.cost_rms_N) / cmp.cost_rms_N["legacy"] * 100)
        assert cmp.improvement_pct["legacy"] > 5.0
        assert set(cmp.parameters["legacy"]) == {"A22", "A23", "B24", "C25", "O_ff"}
        assert set(cmp.nrmse_pct) == {"velocity", "legacy"}


def test_cross_validation_holds_out_each_speed(nine_report):
    for lc in nine_report.load_cases:
        assert [f.held_out for f in lc.cross_validation] == lc.runs
        assert [f.speed_kmh for f in lc.cross_validation] == [60.0, 80.0, 100.0]
        for f, p in zip(lc.cross_validation, lc.per_run, strict=True):
            # Scored on data it did not see: no better than the in-sample fit of that run.
            assert f.nrmse_pct >= p.nrmse_pct * 0.999
            assert set(f.parameters) == set(lc.parameters)


def test_single_speed_skips_cross_validation_with_a_warning(load_case_runs):
    rep = fit_runs(load_case_runs[:1], FitOptions(compare=()))
    assert rep.load_cases[0].cross_validation == []
    assert any("cross-validation skipped" in w for w in rep.load_cases[0].warnings)


def test_identifiability_warning_names_b24_and_offset(nine_report):
    """The synthetic F_zh is quasi-static: B24 trades off against O_ff (docs/domain.md, "Identifiability")."""
    assert any("B24" in w and "O_ff" in w for w in nine_report.load_cases[1].warnings)


# -- options --------------------------------------------------------------------------------


def test_fixed_parameters_and_bound_overrides(load_case_runs):
    rep = fit_runs(load_case_runs, FitOptions(compare=(), cross_validate=False,
                                              fixed={"A23": 0.0}, bounds={"A21": (-500.0, 500.0)}))
    lc = rep.load_cases[0]
    assert lc.parameters["A23"] == 0.0 and lc.fixed == {"A23": 0.0}
    assert lc.std_errors["A23"] is None and "A23" not in lc.correlation and "A23" not in lc.bounds
    assert lc.bounds["A21"] == [-500.0, 500.0]
    assert lc.pso.n_dims == 5
    assert lc.pso_oracle_gap_pct < 0.1


def test_window_restricts_the_samples(load_case_runs):
    rep = fit_runs(load_case_runs, FitOptions(compare=(), cross_validate=False, window_s=(0.0, 9.0)))
    lc = rep.load_cases[0]
    for run, p in zip(load_case_runs, lc.per_run, strict=True):
        assert p.n_samples == int(run.window(0.0, 9.0).sum()) < run.n_samples


def test_weights_favour_a_run(load_case_runs):
    plain = fit_runs(load_case_runs, QUICK).load_cases[0].per_run_by_name()
    heavy = fit_runs(load_case_runs, FitOptions(compare=(), cross_validate=False,
                                                weights={"BR20060": 50.0})).load_cases[0]
    assert heavy.per_run_by_name()["BR20060"].rmse_N < plain["BR20060"].rmse_N
    assert heavy.per_run_by_name()["BR20060"].weight == 50.0


def test_time_budget_and_options_round_trip(load_case_runs):
    options = FitOptions(compare=(), cross_validate=False, time_budget_s=1e-4, ftol=-1.0,
                         iterations=10**6, restarts=2, window_s=(0.0, 9.0), bounds={"A21": (-1.0, 1.0)})
    lc = fit_runs(load_case_runs, options).load_cases[0]
    assert lc.pso.stop_reasons == ["time", "time"]
    back = FitOptions.from_dict(options.to_dict())
    assert back == options
    with pytest.raises(FitInputError, match="unknown fit option.*swarm_size"):
        FitOptions.from_dict({"swarm_size": 3})


class FakeClock:
    """``time.perf_counter`` that advances one tick per reading: the swarms' time is their
    iterations, whatever the machine's load."""

    def __init__(self, tick_s: float):
        self.now, self.tick_s = 0.0, tick_s

    def __call__(self) -> float:
        self.now += self.tick_s
        return self.now


def test_time_budget_covers_the_whole_job(nine_runs, monkeypatch):
    """One budget for all load cases, restarts, compared models and cross-validation folds,
    shared out so that the last load case is not starved, and the report says it cut the search
    (each swarm alone would run for ever: no stall stop, a million iterations)."""
    import time

    clock = FakeClock(1e-3)
    monkeypatch.setattr(time, "perf_counter", clock)
    budget = 3.0
    seen = []
    rep = fit_runs(nine_runs, FitOptions(time_budget_s=budget, iterations=10**6, ftol=-1.0,
                                         restarts=2, particles=10),
                   callback=lambda p: seen.append(p.fraction))
    assert rep.elapsed_s <= budget * 1.05
    swarms = [lc.pso for lc in rep.load_cases]
    assert all(r == "time" for p in swarms for r in p.stop_reasons)
    # 3 load cases x (fit + legacy; the folds of these linear models need no swarm, their
    # polish starts from the least-squares optimum) x 2 restarts share it: each gets some.
    first, last = swarms[0].iterations_per_restart, swarms[-1].iterations_per_restart
    assert min(last) >= 5 and min(last) >= 0.3 * max(first)
    assert any("time budget of 3 s for the whole job cut the search short" in w
               and "6 swarms" in w for w in rep.warnings)
    assert all(any("time budget cut 2 of 2 restarts" in w for w in lc.warnings)
               for lc in rep.load_cases)
    assert all(b >= a for a, b in zip(seen, seen[1:], strict=False)) and seen[-1] == 1.0
    # Without a budget: no such warning.
    monkeypatch.undo()
    quick = fit_runs(nine_runs[:3], QUICK)
    assert not any("time budget" in w for w in quick.warnings + quick.load_cases[0].warnings)


def test_progress_and_cancellation(nine_runs):
    seen = []

    def record(p):
        seen.append(p)

    rep = fit_runs(nine_runs, FitOptions(restarts=2), callback=record)
    fractions = [p.fraction for p in seen]
    assert all(b >= a for a, b in zip(fractions, fractions[1:], strict=False))
    assert fractions[0] > 0
    # Linear swarms stall long before their iteration budget, so the iterations alone never
    # reach the end; the final call does, exactly.
    stalled = [r for lc in rep.load_cases for r in lc.pso.stop_reasons]
    assert "stall" in stalled
    assert fractions[-2] < 1.0 and fractions[-1] == 1.0
    assert seen[-1].stage == "done" and [p.stage for p in seen].count("done") == 1
    # The folds of these linear models run no swarm (their polish starts from the optimum).
    assert {p.stage for p in seen[:-1]} == {"fit", "compare"}
    assert {p.load_case for p in seen} == {0, 1, 2} and seen[0].n_load_cases == 3
    assert {p.model for p in seen} == {"velocity", "legacy"}
    assert all(p.best_cost_rms_N > 0 and p.elapsed_s >= 0 for p in seen)

    calls = []

    def cancel_at_five(p):
        calls.append(p)
        return len(calls) == 5

    with pytest.raises(FitCancelled):
        fit_runs(nine_runs, FitOptions(), callback=cancel_at_five)
    assert len(calls) == 5


# -- known answers (lmfit's spirit) ---------------------------------------------------------

VELOCITY_TRUE = [150.0, 21000.0, 0.2, 0.3, 8000.0, -40000.0]


def _within_sigmas(lc, truth: dict[str, float], k: float = 5.0) -> None:
    for name, value in truth.items():
        se = lc.std_errors[name]
        assert se is not None and se > 0, name
        assert abs(lc.parameters[name] - value) < k * se, (name, lc.parameters[name], value, se)


@pytest.mark.parametrize("name,theta", [
    ("velocity", VELOCITY_TRUE),
    ("legacy", VELOCITY_TRUE[1:]),
    ("two-mode", [*VELOCITY_TRUE, 20.0, 5000.0, 0.0, 0.1, 2000.0, -30000.0]),
])
def test_linear_models_recover_known_coefficients(load_case_runs, made_by, name, theta):
    model = get_model(name)
    runs = made_by(model, theta, load_case_runs, noise_N=300.0, seed=11)
    lc = fit_runs(runs, FitOptions(model=name, compare=(), cross_validate=False)).load_cases[0]
    _within_sigmas(lc, dict(zip(model.param_names, theta, strict=True)))
    assert lc.pso_oracle_gap_pct < 0.1
    assert lc.cost_rms_N == pytest.approx(300.0, rel=0.1)  # the noise level


def test_lagged_model_recovers_known_coefficients(load_case_runs, made_by):
    model = get_model("lagged")
    wn, zeta = 9.0, 0.5
    theta = [*VELOCITY_TRUE, 2 * zeta / wn, zeta]
    runs = made_by(model, theta, load_case_runs, noise_N=300.0, seed=12)
    lc = fit_runs(runs, FitOptions(model="lagged", compare=(), cross_validate=False)).load_cases[0]
    assert lc.pso.mode == "separable" and lc.pso.n_dims == 2
    assert lc.oracle_cost_rms_N is None
    _within_sigmas(lc, dict(zip(model.param_names, theta, strict=True)))
    assert lc.parameters["tau"] == pytest.approx(2 * zeta / wn, rel=0.05)
    # the natural frequency is reported as a derived quantity, with its standard error
    d = lc.derived["wn"]
    assert d["unit"] == "rad/s" and "2 zeta / tau" in d["description"]
    assert d["value"] == pytest.approx(2 * lc.parameters["zeta"] / lc.parameters["tau"])
    assert d["value"] == pytest.approx(wn, rel=0.05)
    assert 0 < d["std_error"] < 0.05 * wn and abs(d["value"] - wn) < 4 * d["std_error"]
    assert lc.cost_rms_N == pytest.approx(300.0, rel=0.1)


@pytest.mark.parametrize("wn,zeta", [(2.0, 0.7), (6.0, 0.5), (200.0, 0.7)],
                         ids=["slow-2", "slow-6", "fast-200"])
def test_lag_search_recovers_slow_and_fast_lags(load_case_runs, made_by, wn, zeta):
    """The delay is searched linearly from 0, zeta (0.1 to 2) by its logarithm: slow and fast lags
    are found by the swarm itself, not only by the polish, on a modest budget."""
    model = get_model("lagged")
    lo, hi = model.nonlinear_bounds(load_case_runs)
    assert lo[0] == 0 and hi[1] / lo[1] > 10
    theta = [*VELOCITY_TRUE, 2 * zeta / wn, zeta]
    runs = made_by(model, theta, load_case_runs, noise_N=300.0, seed=12)
    lc = fit_runs(runs, FitOptions(model="lagged", compare=(), cross_validate=False, particles=20,
                                   iterations=40, restarts=2, seed=0)).load_cases[0]
    assert lc.pso.log_scaled == ["zeta"]
    assert lc.pso.to_dict()["log_scaled"] == ["zeta"]
    _within_sigmas(lc, {k: v for k, v in zip(model.param_names, theta, strict=True)
                        if not (wn > 100 and k == "zeta")})
    assert lc.pso_cost_rms_N <= 1.01 * lc.cost_rms_N
    assert lc.cost_rms_N == pytest.approx(300.0, rel=0.1)
    # Nothing else is log-scaled: tau and K2 start at 0, linear ones are signed.
    k2 = fit_runs(runs, FitOptions(model="lagged", model_options={"fz_source": "load-transfer"},
                                   compare=(), cross_validate=False, particles=10, iterations=5,
                                   restarts=1)).load_cases[0]
    assert k2.pso.log_scaled == ["zeta"] and "K2" in k2.bounds


def test_a_fast_lag_reports_its_delay_well_determined(load_case_runs, made_by):
    """A lag above the Nyquist frequency acts as a sub-sample delay: its delay tau, now a
    parameter, is well determined while zeta (and so wn) is not."""
    model = get_model("lagged")
    wn, zeta = 200.0, 0.7
    runs = made_by(model, [*VELOCITY_TRUE, 2 * zeta / wn, zeta], load_case_runs, noise_N=300.0,
                   seed=12)
    rep = fit_runs(runs, FitOptions(model="lagged", compare=(), cross_validate=False, particles=20,
                                    iterations=40, restarts=2))
    lc = rep.load_cases[0]
    tau, se = lc.parameters["tau"], lc.std_errors["tau"]
    assert se is not None and 0 < se < 0.05 * tau
    assert abs(tau - 2 * zeta / wn) < 3 * se
    se_zeta = lc.std_errors["zeta"]
    assert se_zeta is None or se_zeta / lc.parameters["zeta"] > 3 * se / tau


def test_load_transfer_k2_is_reported_as_not_identifiable(load_case_runs, made_by):
    """With F_zh from the load-transfer equation, B24 F_zh = B24 F_static - B24 K2 (...) a_x2:
    only B24 K2 and B24 F_static + O_ff are determined. The fit must say so."""
    model = get_model("velocity", fz_source="load-transfer")
    theta = [*VELOCITY_TRUE, 0.95]
    runs = made_by(model, theta, load_case_runs, noise_N=300.0, seed=13)
    lc = fit_runs(runs, FitOptions(compare=(), cross_validate=False,
                                   model_options={"fz_source": "load-transfer"})).load_cases[0]
    assert lc.cost_rms_N == pytest.approx(300.0, rel=0.1)
    text = " ".join(lc.warnings)
    assert "B24" in text and "O_ff" in text


# -- the reference dataset (nine runs from model.reference) ---------------------------------


@pytest.fixture(scope="module")
def reference_runs(request):
    try:
        directory = request.getfixturevalue("reference_dir")
    except pytest.FixtureLookupError:
        pytest.skip("the reference_dir fixture (model.reference's nine runs) is not available yet")
    from model.formats import expand_inputs, read_run

    return [read_run(path, **kwargs) for path, kwargs in expand_inputs([directory])]


def test_reference_dataset_pso_reaches_the_oracle(reference_runs):
    rep = fit_runs(reference_runs)
    assert [lc.payload_kg for lc in rep.load_cases] == [10000.0, 20000.0, 30000.0]
    for lc in rep.load_cases:
        assert len(lc.runs) == 3
        assert lc.pso_oracle_gap_pct < 0.1, (lc.payload_kg, lc.pso_oracle_gap_pct)
        assert all(p.nrmse_pct < 50 for p in lc.per_run)
        assert [f.held_out for f in lc.cross_validation] == lc.runs
    for cmp in rep.comparison:
        assert cmp.cost_rms_N["legacy"] >= cmp.cost_rms_N["velocity"]
