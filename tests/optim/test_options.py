"""The one check of a fit request (optim.options.check) and FitOptions' dict form."""

from __future__ import annotations

import json

import pytest

from model.hitch import MODELS
from model.hitch_naive import synthetic_braking_run
from optim.options import (
    DEFAULT_MODEL,
    FitOptions,
    FitRequestError,
    RunMeta,
    check,
    check_run_names,
    group_by_payload,
    roles_of_channels,
)
from optim.result import FitInputError

ALL_ROLES = frozenset({"hitch_fx", "hitch_fz", "speed", "accel", "displacement", "brake"})


def metas(*names: str, payload_kg: float | None = 20000.0, roles=ALL_ROLES) -> list[RunMeta]:
    return [RunMeta(n, payload_kg=payload_kg, speed_kmh=60.0, roles=roles, source=f"id-{n}")
            for n in names]


RUNS = metas("BR20060", "BR20080")


def test_a_good_request_passes_and_gives_the_primary_model():
    model = check(FitOptions(), RUNS)
    assert model.name == DEFAULT_MODEL == FitOptions().model
    assert DEFAULT_MODEL in MODELS
    check(FitOptions(model="lagged", compare=("velocity",), weights={"BR20060": 2.0},
                     bounds={"A21": (-1.0, 1.0)}, fixed={"O_ff": 0.0}, window_s=(0.0, None)),
          RUNS)


@pytest.mark.parametrize("options, field, kind, words", [
    (FitOptions(model="quadratic"), "model", "unknown-model", ["'quadratic'", "velocity"]),
    (FitOptions(compare=("cubic",)), "compare", "unknown-model", ["cubic"]),
    (FitOptions(model_options={"fz_source": "telepathy"}), "model_options", "model-options",
     ["telepathy"]),
    (FitOptions(particles=1), "particles", "options", ["particles"]),
    (FitOptions(iterations=0), "iterations", "options", ["iterations"]),
    (FitOptions(method="newton"), "method", "options", ["newton"]),
    (FitOptions(window_s=(5.0, 1.0)), "window_s", "window", ["window_s stop"]),
    (FitOptions(bounds={"A99": (0.0, 1.0)}), "bounds", "unknown-parameter", ["A99", "A21"]),
    (FitOptions(fixed={"Q": 1.0}), "fixed", "unknown-parameter", ["Q", "O_ff"]),
    (FitOptions(bounds={"A21": (5.0, 1.0)}), "bounds", "bounds", ["A21", "low bound"]),
    (FitOptions(bounds={"A21": (0.0, 1.0)}, fixed={"A21": 0.5}), "fixed", "bounds",
     ["A21", "both"]),
    (FitOptions(fixed=dict.fromkeys(("A21", "A22", "A23", "B24", "C25", "O_ff"), 0.0)),
     "fixed", "bounds", ["every parameter", "nothing left"]),
    (FitOptions(weights={"BR99999": 1.0}), "weights", "weights", ["BR99999", "BR20060"]),
    (FitOptions(weights={"BR20060": -1.0}), "weights", "weights", ["'BR20060'", ">= 0"]),
])
def test_each_refusal_names_its_field(options, field, kind, words):
    with pytest.raises(FitRequestError) as info:
        check(options, RUNS)
    assert info.value.field == field and info.value.kind == kind
    for word in words:
        assert word in str(info.value), str(info.value)
    assert isinstance(info.value, FitInputError)  # callers catching the engine's error see it


def test_no_runs_and_duplicate_names():
    with pytest.raises(FitRequestError, match="no runs") as info:
        check(FitOptions(), [])
    assert info.value.field == "runs"
    with pytest.raises(FitRequestError, match="runs id-a and id-b are both named 'BR20060'"):
        check(FitOptions(), [RunMeta("BR20060", 1.0, source="id-a"),
                             RunMeta("BR20060", 2.0, source="id-b")])
    with pytest.raises(FitRequestError, match="several runs are named 'x'") as info:
        check_run_names([RunMeta("x"), RunMeta("y"), RunMeta("x")])
    assert info.value.kind == "duplicate-run-name"


def test_runs_without_payload_need_single_group():
    runs = metas("stop_a", "stop_b", payload_kg=None)
    with pytest.raises(FitRequestError) as info:
        check(FitOptions(), runs)
    message = str(info.value)
    assert message.startswith("no payload for stop_a, stop_b")
    for word in ("'stop_a'", "BRmmsss", "manifest.json", "payload_kg", "--payload-kg",
                 "single_group"):
        assert word in message
    assert info.value.field == "payload_kg" and info.value.details["runs"] == ["stop_a", "stop_b"]
    check(FitOptions(single_group=True), runs)


def test_missing_channels_are_checked_when_the_roles_are_known():
    no_fz = metas("BR20060", roles=ALL_ROLES - {"hitch_fz"})
    with pytest.raises(FitRequestError) as info:
        check(FitOptions(compare=()), no_fz)
    assert info.value.kind == "missing-channel" and info.value.details["roles"] == ["hitch_fz"]
    assert "BR20060 (id-BR20060)" in str(info.value) and "Fz_H" in str(info.value)
    # F_zh from the load transfer needs no F_zh channel.
    check(FitOptions(compare=(), model_options={"fz_source": "load-transfer"}), no_fz)
    # Unknown roles (None): left to the engine, which names the file's channel as it reads it.
    check(FitOptions(compare=()), [RunMeta("BR20060", 20000.0)])
    # A compared model's channels count too: legacy reads no speed, velocity does.
    no_speed = metas("BR20060", roles=ALL_ROLES - {"speed"})
    assert check(FitOptions(model="legacy", compare=()), no_speed).name == "legacy"
    with pytest.raises(FitRequestError, match="speed.*'velocity' needs"):
        check(FitOptions(model="legacy", compare=("velocity",)), no_speed)


def test_roles_of_stored_channels_and_of_a_run():
    assert roles_of_channels({"speed": "Vx", "hitch_fx": "Fx_H"}) == {
        "speed", "accel", "displacement", "hitch_fx"}
    assert roles_of_channels(["hitch_fx"]) == {"hitch_fx"}
    run = synthetic_braking_run("BR20080")
    meta = RunMeta.of_run(run, source="file.csv")
    assert (meta.name, meta.payload_kg, meta.speed_kmh) == ("BR20080", 20000.0, 80.0)
    assert {"hitch_fx", "hitch_fz", "speed", "accel", "displacement", "brake"} <= meta.roles
    assert "hitch_fz" not in RunMeta.of_run(run.replace(hitch_fz_N=None)).roles
    assert RunMeta.of_run(run, with_roles=False).roles is None
    check(FitOptions(), [meta])


def test_group_by_payload_uses_the_same_payload_rule():
    a = synthetic_braking_run("BR10060", payload_kg=10000.0, speed_kmh=60.0)
    b = synthetic_braking_run("BR20060", payload_kg=20000.0, speed_kmh=60.0)
    assert [p for p, _ in group_by_payload([b, a])] == [10000.0, 20000.0]
    with pytest.raises(FitRequestError, match="no payload for anon") as info:
        group_by_payload([a.replace(payload_kg=None, name="anon")])
    assert info.value.field == "payload_kg"
    assert group_by_payload([a, b], single_group=True)[0][0] is None


def test_options_survive_their_dict_form():
    options = FitOptions(model="lagged", model_options={"fz_source": "load-transfer"},
                         compare=("velocity", "legacy"), particles=12, window_s=(0.5, None),
                         bounds={"A21": (-1.0, 2.0)}, fixed={"O_ff": 0.0},
                         weights={"BR20060": 2.0}, single_group=True, cross_validate=False,
                         ftol=0.0, seed=7)
    stored = json.loads(json.dumps(options.to_dict(), allow_nan=False))
    assert FitOptions.from_dict(stored) == options
    with pytest.raises(FitInputError, match="unknown fit option.*swarm"):
        FitOptions.from_dict({**stored, "swarm": 3})
