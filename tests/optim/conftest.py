"""Runs for the fitting tests: braking-like runs in memory, and runs whose F_xh a model made."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest

from model.hitch import HitchModel
from model.hitch_naive import synthetic_braking_run
from model.run import Run

SPEEDS_KMH = (60.0, 80.0, 100.0)
PAYLOADS_KG = (10000.0, 20000.0, 30000.0)


def thesis_name(payload_kg: float, speed_kmh: float) -> str:
    return f"BR{int(payload_kg // 1000):02d}{int(speed_kmh):03d}"


def _braking_runs(
    payloads_kg: Sequence[float] = (20000.0,),
    speeds_kmh: Sequence[float] = SPEEDS_KMH,
    *,
    rate_hz: float = 40.0,
    seed: int = 0,
    trailer_accel: bool = False,
) -> list[Run]:
    """One synthetic braking run per payload and speed, named like the thesis's."""
    runs = []
    k = 0
    for p in payloads_kg:
        for v in speeds_kmh:
            runs.append(synthetic_braking_run(
                thesis_name(p, v), payload_kg=p, speed_kmh=v, rate_hz=rate_hz, seed=seed + k,
                trailer_accel=trailer_accel, peak_decel_g=0.45 + 0.0005 * v,
            ))
            k += 1
    return runs


def _made_by(model: HitchModel, theta: Sequence[float], runs: Sequence[Run], *, noise_N: float,
            seed: int) -> list[Run]:
    """``runs`` with F_xh replaced by ``model``'s prediction at ``theta`` plus white noise."""
    rng = np.random.default_rng(seed)
    out = []
    for run in runs:
        pred = model.predict(np.asarray(theta, dtype=np.float64)[None, :], run)[0]
        out.append(run.replace(hitch_fx_N=pred + noise_N * rng.standard_normal(run.n_samples)))
    return out


@pytest.fixture(scope="session")
def braking_runs():
    """Factory: ``braking_runs(payloads_kg=(20000,), speeds_kmh=(60, 80, 100), rate_hz=40, ...)``."""
    return _braking_runs


@pytest.fixture(scope="session")
def made_by():
    """Factory: ``made_by(model, theta, runs, noise_N=..., seed=...)``, runs whose F_xh the model made."""
    return _made_by


@pytest.fixture(scope="session")
def nine_runs() -> list[Run]:
    """Three load cases x three speeds at 40 Hz."""
    return _braking_runs(PAYLOADS_KG)


@pytest.fixture(scope="session")
def load_case_runs() -> list[Run]:
    """One load case (20 t), three speeds at 40 Hz."""
    return _braking_runs()
