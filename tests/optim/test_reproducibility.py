"""Same seed, same result: sequentially, in threads side by side, and whatever else uses np.random."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from optim.fit import FitOptions, fit_runs

TIMING_KEYS = {"elapsed_s", "objective_s", "timings"}


def _strip_timing(value):
    if isinstance(value, dict):
        return {k: _strip_timing(v) for k, v in value.items() if k not in TIMING_KEYS}
    if isinstance(value, list):
        return [_strip_timing(v) for v in value]
    return value


def test_same_seed_same_report(nine_runs):
    a = _strip_timing(fit_runs(nine_runs, FitOptions(seed=3)).to_dict())
    b = _strip_timing(fit_runs(nine_runs, FitOptions(seed=3)).to_dict())
    assert a == b


def test_another_seed_another_swarm_same_optimum(load_case_runs):
    a = fit_runs(load_case_runs, FitOptions(seed=1, compare=(), cross_validate=False)).load_cases[0]
    b = fit_runs(load_case_runs, FitOptions(seed=2, compare=(), cross_validate=False)).load_cases[0]
    assert a.pso.history != b.pso.history
    assert a.pso.restart_seeds != b.pso.restart_seeds
    for name, value in a.parameters.items():
        assert abs(value - b.parameters[name]) <= 1e-4 * max(abs(value), a.std_errors[name])


def test_two_fits_at_once_in_threads_match_sequential_ones(nine_runs, load_case_runs):
    jobs = [(nine_runs, FitOptions(seed=5, restarts=2)),
            (load_case_runs, FitOptions(seed=6, model="lagged", compare=(), cross_validate=False,
                                        restarts=2, iterations=30, particles=20)),
            (load_case_runs, FitOptions(seed=7, model="legacy", compare=("velocity",)))]
    sequential = [_strip_timing(fit_runs(r, o).to_dict()) for r, o in jobs]

    stop = threading.Event()

    def hammer_global_random():
        # Someone else in the process drawing from np.random all the time.
        while not stop.is_set():
            np.random.uniform(size=100)  # noqa: NPY002
            stop.wait(1e-4)

    noise = threading.Thread(target=hammer_global_random, daemon=True)
    noise.start()
    try:
        with ThreadPoolExecutor(max_workers=3) as pool:
            parallel = list(pool.map(lambda job: _strip_timing(fit_runs(*job).to_dict()), jobs))
    finally:
        stop.set()
        noise.join()
    assert parallel == sequential


def test_a_fit_leaves_the_global_random_state_alone(load_case_runs):
    np.random.seed(2024)  # noqa: NPY002
    before = np.random.get_state()  # noqa: NPY002
    fit_runs(load_case_runs, FitOptions(compare=(), cross_validate=False))
    after = np.random.get_state()  # noqa: NPY002
    assert np.array_equal(before[1], after[1]) and before[2:] == after[2:]
