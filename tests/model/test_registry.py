"""The catalogue: the package's own models, and models other packages declare as entry points."""

from __future__ import annotations

import sys

import pytest

from model.hitch import (
    ENTRY_POINT_GROUP,
    ENTRY_POINT_PROBLEMS,
    MODELS,
    get_model,
    load_entry_points,
)

PLUGIN = '''
import numpy as np
from model.hitch import HitchModel, Parameter


class OffsetOnly(HitchModel):
    name = "offset-only"
    description = "a constant hitch force"

    def _linear_parameters(self):
        return (Parameter("O_ff", "N", "offset"),)

    def _column_roles(self):
        return ()

    def _columns(self, signals, fz_N):
        return -np.ones((fz_N.shape[0], 1))


NOT_A_MODEL = 42
'''


@pytest.fixture
def plugin_on_path(tmp_path, monkeypatch):
    (tmp_path / "hitch_plugin_mod.py").write_text(PLUGIN)
    info = tmp_path / "hitch_plugin-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: hitch-plugin\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(
        f"[{ENTRY_POINT_GROUP}]\noffset = hitch_plugin_mod:OffsetOnly\n"
        "broken = hitch_plugin_mod:NOT_A_MODEL\nmissing = hitch_plugin_nowhere:Model\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield
    MODELS.pop("offset-only", None)
    sys.modules.pop("hitch_plugin_mod", None)


def test_builtin_models_are_registered_and_no_entry_point_failed():
    assert list(MODELS)[:4] == ["velocity", "legacy", "two-mode", "lagged"]
    assert ENTRY_POINT_PROBLEMS == []


def test_entry_point_models_join_the_catalogue_and_bad_ones_are_reported(plugin_on_path):
    problems = load_entry_points()
    assert "offset-only" in MODELS
    assert get_model("offset-only").param_names == ("O_ff",)
    text = "\n".join(problems)
    assert len(problems) == 2, text
    assert "'broken'" in text and "is not a named HitchModel subclass" in text
    assert "'missing'" in text and "failed to load" in text
