"""The swarm: known optima, pyswarms equivalence, penalties, budgets, cancellation, logging."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from optim import pso
from optim.result import FitCancelled

REPO = Path(__file__).resolve().parents[2]


def sphere(x: np.ndarray) -> np.ndarray:
    return np.sum((x - 0.3) ** 2, axis=1)


def rosenbrock(x: np.ndarray) -> np.ndarray:
    return np.sum(100.0 * (x[:, 1:] - x[:, :-1] ** 2) ** 2 + (1.0 - x[:, :-1]) ** 2, axis=1)


def test_sphere_optimum_found():
    r = pso.minimize(sphere, -5 * np.ones(4), 5 * np.ones(4), seed=1, iterations=300)
    np.testing.assert_allclose(r.x, 0.3, atol=1e-5)
    assert r.cost < 1e-9
    assert len(r.restart_costs) == 3 and len(r.history) == 3


def test_rosenbrock_optimum_found():
    r = pso.minimize(rosenbrock, -2 * np.ones(3), 2 * np.ones(3), seed=3, particles=40,
                     iterations=1500, restarts=2, ftol=1e-12, stall_iterations=100)
    np.testing.assert_allclose(r.x, 1.0, atol=2e-3)
    assert r.cost < 1e-5


def test_optimum_at_a_bound_is_reached():
    """bh_strategy='intermediate' lets the swarm settle on the bound."""
    r = pso.minimize(lambda x: np.sum((x - 2.0) ** 2, axis=1), -np.ones(2), 2 * np.ones(2),
                     seed=0, iterations=300)
    np.testing.assert_allclose(r.x, 2.0, atol=1e-4)
    assert np.all(r.x <= 2.0)


def test_history_is_pyswarms_own_loop_draw_for_draw():
    """Our step-by-step driver with a private RandomState reproduces GlobalBestPSO.optimize after
    np.random.seed(restart seed) exactly."""
    lo, hi = -np.ones(3), np.ones(3)
    r = pso.minimize(sphere, lo, hi, particles=12, iterations=30, restarts=2, seed=7,
                     ftol=-np.inf, stall_iterations=10**6)
    saved = np.random.get_state()  # noqa: NPY002 - pyswarms uses the global state
    try:
        for k, s in enumerate(r.seeds):
            np.random.seed(s)  # noqa: NPY002
            with pso.quiet_pyswarms():
                opt = pso.GlobalBestPSO(n_particles=12, dimensions=3, options=pso.CLERC,
                                        bounds=(lo.copy(), hi.copy()), bh_strategy="intermediate")
            # Our swarm works in [-1, 1], which here are the native bounds already.
            cost, pos = opt.optimize(sphere, iters=30, verbose=False)
            assert r.history[k] == [float(c) for c in opt.cost_history]
            assert r.restart_costs[k] == float(cost)
            np.testing.assert_array_equal(r.restart_x[k], pos)
    finally:
        np.random.set_state(saved)  # noqa: NPY002


def test_seed_determines_result_and_seeds_differ():
    a = pso.minimize(rosenbrock, -2 * np.ones(2), 2 * np.ones(2), seed=5, iterations=50)
    b = pso.minimize(rosenbrock, -2 * np.ones(2), 2 * np.ones(2), seed=5, iterations=50)
    c = pso.minimize(rosenbrock, -2 * np.ones(2), 2 * np.ones(2), seed=6, iterations=50)
    assert a.history == b.history and np.array_equal(a.x, b.x)
    assert a.history != c.history
    assert len(set(a.seeds)) == 3
    assert pso.restart_seeds(5, 3) == a.seeds


def test_global_random_state_untouched():
    np.random.seed(123)  # noqa: NPY002
    before = np.random.get_state()  # noqa: NPY002
    pso.minimize(sphere, -np.ones(2), np.ones(2), seed=0, iterations=20)
    after = np.random.get_state()  # noqa: NPY002
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2] == after[2]


def test_non_finite_costs_become_a_finite_penalty():
    def nasty(x):
        c = np.sum(x**2, axis=1)
        c[x[:, 0] > 0] = np.nan
        c[x[:, 1] > 0.5] = np.inf
        return c

    r = pso.minimize(nasty, -np.ones(2), np.ones(2), seed=0, iterations=60)
    assert np.isfinite(r.cost) and r.cost < 1e-3

    r = pso.minimize(lambda x: np.full(x.shape[0], np.nan), -np.ones(2), np.ones(2), seed=0,
                     iterations=5, restarts=1)
    assert r.cost == pso.PENALTY_COST


def test_objective_must_return_one_cost_per_particle():
    with pytest.raises(ValueError, match="one cost per particle"):
        pso.minimize(lambda x: np.sum(x), -np.ones(2), np.ones(2), iterations=2)


def test_stall_stop_and_iteration_budget():
    r = pso.minimize(lambda x: np.ones(x.shape[0]), -np.ones(2), np.ones(2), seed=0,
                     iterations=500, restarts=1, stall_iterations=10)
    assert r.stop_reasons == ["stall"] and r.iterations == [11]
    r = pso.minimize(sphere, -np.ones(2), np.ones(2), iterations=7, restarts=2, ftol=-np.inf)
    assert r.stop_reasons == ["iterations", "iterations"] and r.iterations == [7, 7]


def test_time_budget_stops_a_restart():
    r = pso.minimize(sphere, -np.ones(2), np.ones(2), iterations=10**6, restarts=1,
                     ftol=-np.inf, time_budget_s=0.05)
    assert r.stop_reasons == ["time"] and 1 <= r.iterations[0] < 10**6


def test_time_budget_is_for_all_restarts_together(monkeypatch):
    """A fake clock (one tick per reading) makes time a count of iterations: the budget is shared
    by the restarts, and one that stops early leaves its time to the others."""
    import time

    class Clock:
        now = 0.0

        def __call__(self):
            self.now += 1e-3
            return self.now

    monkeypatch.setattr(time, "perf_counter", Clock())
    r = pso.minimize(sphere, -np.ones(2), np.ones(2), iterations=10**6, restarts=3,
                     ftol=-np.inf, time_budget_s=0.3)
    assert r.stop_reasons == ["time"] * 3
    assert r.elapsed_s <= 0.3 + 0.01
    assert max(r.iterations) - min(r.iterations) <= 2  # equal shares
    calls = []

    def flat_first(x):
        # Restart 0 sees a flat cost and stalls at once; the others see one that always
        # improves (so they never stall) and may use its time.
        calls.append(1)
        return np.full(x.shape[0], 1.0 if len(calls) <= 11 else 1.0 / len(calls))

    r = pso.minimize(flat_first, -np.ones(2), np.ones(2), iterations=10**6, restarts=3,
                     ftol=0.0, stall_iterations=10, time_budget_s=0.3)
    assert r.stop_reasons[0] == "stall" and r.iterations[0] == 11
    assert r.stop_reasons[1:] == ["time", "time"]
    assert min(r.iterations[1:]) > 1.2 * r.iterations[0]
    assert abs(r.iterations[1] - r.iterations[2]) <= 2


def test_wide_positive_bounds_are_searched_by_their_logarithm():
    lo, hi = np.array([0.5, 0.1, 0.0, -3.0, 2.0]), np.array([503.0, 2.0, 3.0, 3.0, 10.0])
    np.testing.assert_array_equal(pso.log_scaled(lo, hi), [True, True, False, False, False])
    space = pso.box_space(lo, hi)
    np.testing.assert_allclose(space.to_native(np.array([space.lower, space.upper])), [lo, hi])
    # The middle of the swarm's box is the geometric middle of a log-searched dimension.
    np.testing.assert_allclose(space.to_native(np.zeros((1, 5)))[0, :2], np.sqrt(lo[:2] * hi[:2]))
    assert space.to_native(np.zeros((1, 5)))[0, 2] == 1.5
    # A swarm looking for a small positive value in [1e-3, 1e3] finds it in log coordinates, on a
    # budget that leaves the linear-coordinate swarm far off (most of its box is above 1).
    def cost(x):
        return np.log(x[:, 0] / 0.01) ** 2

    lo1, hi1 = np.array([1e-3]), np.array([1e3])
    logged = pso.minimize(cost, lo1, hi1, particles=8, iterations=25, restarts=1, seed=0)
    linear = pso.minimize(cost, lo1, hi1, particles=8, iterations=25, restarts=1, seed=0,
                          space=pso.box_space(lo1, hi1, log=np.array([False])))
    assert logged.options["log_dims"] == [0] and linear.options["log_dims"] == []
    assert logged.x[0] == pytest.approx(0.01, rel=2e-3)
    assert linear.cost > 100 * logged.cost
    with pytest.raises(ValueError, match="positive lower bound"):
        pso.box_space(np.array([-1.0]), np.array([1.0]), log=np.array([True]))
    # Whitened dimensions never are: their cost is quadratic in native units.
    white = pso.whitened_space(np.array([1.0, 1.0]), np.array([100.0, 100.0]), np.eye(1),
                               np.array([0]))
    np.testing.assert_array_equal(white.log_mask, [False, True])


def test_callback_sees_every_iteration_and_can_cancel():
    seen = []

    def cb(restart, iteration, best):
        seen.append((restart, iteration, best))
        return restart == 1 and iteration == 3

    with pytest.raises(FitCancelled):
        pso.minimize(sphere, -np.ones(2), np.ones(2), iterations=10, restarts=3, ftol=-np.inf,
                     callback=cb)
    assert seen[:10] == [(0, i, seen[i - 1][2]) for i in range(1, 11)]
    assert seen[-1][:2] == (1, 3) and len(seen) == 13  # nothing evaluated after the cancel
    bests = [b for r, _, b in seen if r == 0]
    assert all(b2 <= b1 for b1, b2 in zip(bests, bests[1:], strict=False))


def test_bad_bounds_are_refused():
    with pytest.raises(ValueError, match="dimension 1"):
        pso.minimize(sphere, np.array([0.0, 1.0]), np.array([1.0, 1.0]))
    with pytest.raises(ValueError, match="particles"):
        pso.minimize(sphere, -np.ones(2), np.ones(2), particles=1)


def test_whitened_space_covers_the_box_and_makes_the_quadratic_round():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((200, 3)) @ np.array([[1.0, 0.999, 0.0], [0.0, 0.04, 0.0],
                                                  [0.0, 0.0, 1e-3]])
    G = A.T @ A
    lo, hi = np.array([-3.0, -3.0, -2000.0]), np.array([3.0, 3.0, 2000.0])
    space = pso.whitened_space(lo, hi, G)
    # The quadratic form is the identity in the swarm's coordinates.
    B = space.basis
    np.testing.assert_allclose(B.T @ G @ B, np.eye(3), atol=1e-9)
    # Every corner of the native box maps inside the swarm's box.
    corners = np.array(np.meshgrid(*zip(lo, hi, strict=True))).reshape(3, -1).T
    u = np.linalg.solve(B, (corners - space.origin).T).T
    assert np.all(u >= space.lower - 1e-9) and np.all(u <= space.upper + 1e-9)
    # A box-scaled dimension stays as it was.
    part = pso.whitened_space(lo, hi, G[:2, :2], np.array([0, 1]))
    assert part.basis[2, 2] == 2000.0 and part.lower[2] == -1.0


def test_whitened_swarm_solves_an_ill_conditioned_quadratic():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((300, 4))
    A[:, 3] = A[:, 2] + 1e-3 * rng.standard_normal(300)   # nearly collinear columns
    A *= np.array([1e-3, 1.0, 10.0, 1e4])
    y = A @ np.array([500.0, -2.0, 0.3, 1e-4]) + rng.standard_normal(300)
    best = np.linalg.lstsq(A, y, rcond=None)[0]

    def cost(theta):
        r = theta @ A.T - y
        return np.sqrt(np.mean(r * r, axis=1))

    c_best = float(cost(best[None, :])[0])
    half = 10 * np.abs(best) + 1.0
    white = pso.minimize(cost, -half, half, space=pso.whitened_space(-half, half, A.T @ A),
                         seed=0, iterations=300)
    box = pso.minimize(cost, -half, half, seed=0, iterations=300)
    assert white.cost <= c_best * (1 + 1e-6)
    assert box.cost > white.cost  # the box-scaled swarm crawls along the valley


# -- logging -------------------------------------------------------------------------------


def test_no_report_log_and_root_logger_untouched(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    pso.minimize(sphere, -np.ones(2), np.ones(2), iterations=5)
    assert not (tmp_path / "report.log").exists()
    assert root.handlers == handlers and root.level == level
    assert os.environ.get("LOG_CFG") is None or os.environ.get("LOG_CFG") != str(pso.LOGGING_CONFIG)


def _fresh_python(code: str, cwd: Path, env: dict[str, str]) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k != "LOG_CFG"}
    full_env.update(env)
    full_env["PYTHONPATH"] = str(REPO)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=cwd, env=full_env,
                          capture_output=True, text=True, timeout=120)


CHILD = """
    import logging, os, sys
    root = logging.getLogger()
    h = logging.StreamHandler(sys.stdout)
    root.addHandler(h); root.setLevel(logging.WARNING)
    other = logging.getLogger("host.app")
    import numpy as np
    from optim import pso
    pso.minimize(lambda x: np.sum(x * x, axis=1), -np.ones(2), np.ones(2), iterations=3)
    assert root.handlers == [h], root.handlers
    assert root.level == logging.WARNING, root.level
    assert not other.disabled
    print("LOG_CFG=" + str(os.environ.get("LOG_CFG")))
"""


def test_fresh_import_writes_no_report_log_in_a_read_only_directory(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        out = _fresh_python(CHILD, ro, {})
    finally:
        ro.chmod(0o755)
    assert out.returncode == 0, out.stderr
    assert "LOG_CFG=None" in out.stdout  # set only while pyswarms configured itself
    assert list(ro.iterdir()) == []


def test_a_users_log_cfg_is_kept_and_cannot_touch_the_root_logger(tmp_path):
    user_cfg = tmp_path / "user_logging.yaml"
    user_cfg.write_text(textwrap.dedent("""
        version: 1
        handlers:
          console: {class: logging.StreamHandler, level: DEBUG}
        root: {handlers: [console], level: DEBUG}
    """))
    out = _fresh_python(CHILD, tmp_path, {"LOG_CFG": str(user_cfg)})
    assert out.returncode == 0, out.stderr
    assert f"LOG_CFG={user_cfg}" in out.stdout
    assert not (tmp_path / "report.log").exists()
