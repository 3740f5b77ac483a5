"""model.summary (the run record of ``inspect --json`` and of stored runs) and model.jsonsafe."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from model.hitch_naive import synthetic_braking_run
from model.jsonsafe import json_safe
from model.run import G0, RawRun, build_run
from model.summary import STATIC_WINDOW_S, summarize

KEYS = ["name", "format", "n_samples", "duration_s", "sample_interval_s", "channels", "payload_kg",
        "speed_kmh", "brake_onset_s", "peak_decel_g", "hitch_fx_min_N", "hitch_fz_static_N"]


def _raw(n: int = 480, *, brake: bool = True, fz: bool = True) -> RawRun:
    t = np.arange(n) * 0.025
    on = t >= 2.0
    ax = np.where(on, -0.5, 0.0)
    v = 60.0 + (np.cumsum(ax) - ax) * 0.025 * G0 * 3.6
    cols = {"Vx": v, "Ax": ax, "Fx_H": np.where(on, -90e3, 2e3)}
    if fz:
        cols["Fz_H"] = np.where(on, 160e3, 147e3) + np.where(t < STATIC_WINDOW_S, 1e3, 0.0)
    if brake:
        cols["Pbk_Con"] = np.where(on, 0.8, 0.0)
    return RawRun("mem.csv", "memory", tuple(cols), (None,) * len(cols),
                  np.column_stack(list(cols.values())), t)


def test_summary_of_a_braking_run():
    rec = summarize(build_run(_raw(), name="BR10060"))
    assert list(rec) == KEYS
    assert (rec["name"], rec["n_samples"], rec["payload_kg"], rec["speed_kmh"]) == (
        "BR10060", 480, 10000.0, 60.0)
    assert rec["duration_s"] == pytest.approx(479 * 0.025)
    assert rec["sample_interval_s"] == pytest.approx(0.025)
    assert rec["brake_onset_s"] == pytest.approx(2.0)
    assert rec["peak_decel_g"] == pytest.approx(0.5)
    assert rec["hitch_fx_min_N"] == -90e3
    # Mean over the 2 s before onset: 1 s at 148 kN, 1 s at 147 kN.
    assert rec["hitch_fz_static_N"] == pytest.approx(147.5e3, rel=1e-3)
    assert {"name": "Vx", "units": "km/h"} in rec["channels"]  # the unit the run assumed
    json.dumps(rec, allow_nan=False)


def test_without_brake_channel_the_static_load_is_the_first_second():
    rec = summarize(build_run(_raw(brake=False), name="BR10060"))
    assert rec["brake_onset_s"] is None
    assert rec["hitch_fz_static_N"] == pytest.approx(148e3)


def test_what_the_channels_cannot_give_is_none():
    rec = summarize(build_run(_raw(fz=False), name="BR10060"))
    assert rec["hitch_fz_static_N"] is None
    run = synthetic_braking_run("BR20080")
    assert summarize(run)["name"] == "BR20080"


@dataclasses.dataclass
class _Point:
    x: float
    tags: tuple[str, ...]


def test_json_safe_makes_plain_json():
    value = {
        "nan": float("nan"), "inf": -math.inf, "f": 1.5, "i": np.int64(3), "b": np.bool_(True),
        "arr": np.array([[1.0, np.nan], [2.0, 3.0]]), "tuple": (1, (2, 3)), 4: "int key",
        "point": _Point(x=np.float32(0.5), tags=("a",)), "path": Path("/x/y"), "set": {3, 1, 2},
        "none": None, "obj": object,
    }
    out = json_safe(value)
    assert out["nan"] is None and out["inf"] is None and out["f"] == 1.5
    assert out["i"] == 3 and type(out["i"]) is int and out["b"] is True
    assert out["arr"] == [[1.0, None], [2.0, 3.0]]
    assert out["tuple"] == [1, [2, 3]] and out["4"] == "int key"
    assert out["point"] == {"x": 0.5, "tags": ["a"]}
    assert out["path"] == "/x/y" and out["set"] == [1, 2, 3] and out["none"] is None
    assert isinstance(out["obj"], str)
    json.dumps(out, allow_nan=False)
