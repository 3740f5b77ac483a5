"""``/models`` (the catalogue) and ``/health``."""

from __future__ import annotations

from service_helpers import upload

from model.hitch import MODELS, get_model


def test_catalogue_lists_every_model_with_parameters_and_units(client):
    r = client.get("/models")
    assert r.status_code == 200
    listed = {m["name"]: m for m in r.json()}
    assert set(listed) == set(MODELS)
    assert {"velocity", "legacy", "two-mode", "lagged"} <= set(listed)
    for name, info in listed.items():
        model = get_model(name)
        assert [p["name"] for p in info["parameters"]] == list(model.param_names)
        assert [p["unit"] for p in info["parameters"]] == list(model.param_units)
        assert info["is_linear"] == model.is_linear
        assert all(p["default_bounds"] is None for p in info["parameters"])
    assert listed["velocity"]["parameters"][0]["name"] == "A21"
    assert listed["velocity"]["parameters"][0]["unit"] == "N s/m"


def test_default_bounds_for_given_runs(client, run_files):
    ids = [upload(client, run_files(f"BR10{s:03d}", 10000, s)).json()["id"] for s in (60, 80)]
    listed = {m["name"]: m for m in client.get("/models", params={"run_ids": ids}).json()}
    for p in listed["velocity"]["parameters"]:
        lo, hi = p["default_bounds"]
        assert lo < 0 < hi and lo == -hi  # sign-free, symmetric
    assert client.get("/models", params={"run_ids": ["nope"]}).status_code == 422


def test_health_reports_database_and_workers(client):
    r = client.get("/health")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    assert body["database"]["ok"] and body["database"]["revision"] == "0005"
    assert body["database"]["backend"] in ("sqlite", "postgresql")
    assert body["workers"] == {"ok": True, "configured": 1, "running": 0, "queued": 0,
                               "pool": "ok"}
