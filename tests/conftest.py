"""Shared fixtures: where the real TruckSim samples are, scratch directories."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

SAMPLES = Path(__file__).resolve().parents[1].parent / "shared" / "samples"

# Property tests: few examples, the same ones every run, by default (the suite stays fast and a
# failure reproduces); HITCHFIT_HYPOTHESIS_PROFILE=slow searches for real (new examples each run,
# remembered in .hypothesis/). No deadline: two cores are shared, timings say nothing here.
settings.register_profile("fast", max_examples=25, deadline=None, derandomize=True, database=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("slow", max_examples=1000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HITCHFIT_HYPOTHESIS_PROFILE", "fast"))


@pytest.fixture(autouse=True)
def _report_files_validate(request):
    """Every report.json a test wrote under its tmp_path validates against the report schema."""
    root = request.getfixturevalue("tmp_path") if "tmp_path" in request.fixturenames else None
    yield
    if root is not None:
        from report_check import assert_valid_report_files

        assert_valid_report_files(root)


@pytest.fixture(scope="session")
def samples_dir() -> Path:
    """``../shared/samples``; tests that need it skip cleanly when it is absent."""
    if not SAMPLES.is_dir():
        pytest.skip("../shared/samples is not present beside this checkout")
    return SAMPLES


@pytest.fixture(scope="session")
def reference_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The nine reference runs ``BR10060`` ... ``BR30100`` as native CSV plus ``manifest.json``.

    Generated once per test session by :func:`model.reference.generate_dataset` at TruckSim's
    0.025 s output interval. Shared by every test that asks for it: treat it as read-only.
    """
    from model.reference import generate_dataset

    out = tmp_path_factory.mktemp("reference")
    generate_dataset(out, fmt="csv-native", interval_s=0.025)
    return out


@pytest.fixture(scope="session")
def reference_runs_20t(reference_dir: Path) -> list:
    """The three 20 t reference runs (60, 80, 100 km/h at 0.025 s), read once: read-only."""
    from model.formats import read_run

    return [read_run(p) for p in sorted(reference_dir.glob("BR20*.csv"))]


@pytest.fixture(scope="session")
def runs_20t_mixed_rates() -> list:
    """One 20 t load case with noise and a 2 degree grade, its runs at three different sample
    intervals (0.025, 0.01 and 0.002 s): read-only."""
    from model.reference import simulate_braking
    from model.run import build_run

    return [build_run(simulate_braking([(20000.0, speed)], interval_s=dt, grade_deg=2.0,
                                       noise=0.01, seed=int(speed))[0])
            for speed, dt in ((60.0, 0.025), (80.0, 0.01), (100.0, 0.002))]
