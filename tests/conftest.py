"""Shared fixtures: where the real TruckSim samples are, scratch directories."""

from __future__ import annotations

from pathlib import Path

import pytest

SAMPLES = Path(__file__).resolve().parents[1].parent / "shared" / "samples"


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
