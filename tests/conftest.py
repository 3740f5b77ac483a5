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
