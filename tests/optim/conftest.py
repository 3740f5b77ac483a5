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


def _reference_dataset(tmp_path_factory: pytest.TempPathFactory, name: str, **kwargs) -> list[Run]:
    from model.formats import expand_inputs, read_run
    from model.reference import generate_dataset

    out = tmp_path_factory.mktemp(name)
    generate_dataset(out, fmt="csv-native", interval_s=0.025, **kwargs)
    return [read_run(path, **kw) for path, kw in expand_inputs([out])]


@pytest.fixture(scope="session")
def second_vehicle_runs(tmp_path_factory) -> list[Run]:
    """The nine braking runs of the reference simulator's second vehicle (a compliant coupling
    and a lighter trailer, ``model.reference_params``), with 1 % sensor noise."""
    from model.reference_params import SECOND_VEHICLE_PARAMS, SECOND_VEHICLE_TARE_KG

    return _reference_dataset(tmp_path_factory, "second-vehicle", params=SECOND_VEHICLE_PARAMS,
                              tare_kg=SECOND_VEHICLE_TARE_KG, noise=0.01, seed=1)


@pytest.fixture(scope="session")
def noisy_grade_runs(tmp_path_factory) -> list[Run]:
    """The nine reference runs on a 3 deg uphill grade with 2 % sensor noise."""
    return _reference_dataset(tmp_path_factory, "noise-grade", noise=0.02, grade_deg=3.0, seed=2)
