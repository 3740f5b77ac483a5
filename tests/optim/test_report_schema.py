"""The report's schema is the engine's report: made from its dataclasses, checked on real fits."""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
from report_check import assert_valid_report_files, report_errors, undeclared_keys

from optim import result
from optim.fit import fit_runs
from optim.options import FitOptions
from optim.report import write_report
from optim.report_schema import json_type, report_json_schema, report_model

DOCS = Path(__file__).resolve().parents[2] / "docs"

DATACLASSES = {
    "FitReport": result.FitReport, "LoadCaseFit": result.LoadCaseFit, "PSOInfo": result.PSOInfo,
    "PolishInfo": result.PolishInfo, "CrossValidationFold": result.CrossValidationFold,
    "PerRunMetrics": result.PerRunMetrics, "ModelComparison": result.ModelComparison,
    "FitSettings": FitOptions,
}


@pytest.fixture(scope="module")
def fitted(braking_runs, tmp_path_factory) -> dict[str, dict]:
    """report.json of a linear fit (compare, cross-validation) and of a nonlinear one."""
    runs = braking_runs(payloads_kg=(10000.0, 20000.0))
    out = {}
    for model, compare in (("velocity", ("legacy",)), ("lagged", ())):
        report = fit_runs(runs, FitOptions(model=model, compare=compare, particles=12,
                                           iterations=15, restarts=2, seed=1))
        d = tmp_path_factory.mktemp(model)
        written = write_report(report, runs, d, plots=False)
        out[model] = json.loads(written["report.json"].read_text())
    return out


def test_every_dataclass_field_is_a_described_field_of_its_model():
    schema = report_json_schema()
    defs = {**schema["$defs"], "FitReport": schema}
    for name, cls in DATACLASSES.items():
        props = defs[name]["properties"]
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in props]
        assert missing == [], f"{name} lacks {missing}"
        undocumented = [f.name for f in dataclasses.fields(cls)
                        if not props[f.name].get("description")]
        assert undocumented == [], f"{name}: no description for {undocumented}"
        assert defs[name]["additionalProperties"] is True
        required = {f.name for f in dataclasses.fields(cls)
                    if f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING}
        assert required <= set(defs[name].get("required", [])), name
    assert schema["required"] == ["load_cases", "model", "schema_version", "settings"]


def test_real_reports_validate_declare_every_key_and_round_trip(fitted):
    for model, doc in fitted.items():
        assert doc["schema_version"] == result.REPORT_SCHEMA_VERSION == 1
        assert report_errors(doc) == [], model
        assert undeclared_keys(doc) == [], model
        assert report_model().model_validate(doc).model_dump(mode="json") == doc, model
    lagged = fitted["lagged"]["load_cases"][0]
    assert lagged["oracle_cost_rms_N"] is None and lagged["pso"]["mode"]
    assert fitted["velocity"]["comparison"] and fitted["velocity"]["load_cases"][0][
        "cross_validation"]


def test_parameters_are_a_typed_mapping():
    lc = report_json_schema()["$defs"]["LoadCaseFit"]["properties"]
    number_or_null = {"anyOf": [{"type": "number"}, {"type": "null"}]}
    assert lc["parameters"]["type"] == "object"
    assert lc["parameters"]["additionalProperties"] == number_or_null
    assert lc["units"]["additionalProperties"] == {"type": "string"}
    per_run = report_json_schema()["$defs"]["PerRunMetrics"]["properties"]
    assert per_run["nrmse_pct"]["anyOf"] == number_or_null["anyOf"]


def test_the_schema_refuses_what_a_reader_could_not_use(fitted):
    doc = fitted["velocity"]
    cases = {
        "no load_cases": lambda d: d.pop("load_cases"),
        "no schema_version": lambda d: d.pop("schema_version"),
        "schema_version 0": lambda d: d.update(schema_version=0),
        "nrmse as text": lambda d: d["load_cases"][0]["per_run"][0].update(nrmse_pct="3 %"),
        "a parameter as text": lambda d: d["load_cases"][0]["parameters"].update(A21="big"),
        "pso without particles": lambda d: d["load_cases"][1]["pso"].pop("particles"),
        "runs not a list": lambda d: d["load_cases"][0].update(runs="BR10060"),
    }
    for what, change in cases.items():
        bad = copy.deepcopy(doc)
        change(bad)
        assert report_errors(bad), what
    # Added fields are not breaking changes (schema_version stays), so they validate.
    more = copy.deepcopy(doc)
    # (names no report has: the ones this test first used, such as certificate, became fields)
    more["future_ranking"] = [{"model": "velocity"}]
    more["load_cases"][0]["future_block"] = {"ok": True}
    more["load_cases"][0]["per_run"][0]["future_metric_pct"] = 4.0
    assert report_errors(more) == []
    assert sorted(undeclared_keys(more)) == ["/future_ranking", "/load_cases/0/future_block",
                                             "/load_cases/0/per_run/0/future_metric_pct"]


def test_report_files_helper_finds_a_bad_file(tmp_path_factory, fitted):
    root = tmp_path_factory.mktemp("bad")
    (root / "fit").mkdir()
    bad = dict(fitted["velocity"], load_cases="none")
    (root / "fit" / "report.json").write_text(json.dumps(bad))
    with pytest.raises(pytest.fail.Exception, match=r"fit/report.json does not validate"):
        assert_valid_report_files(root)


def test_the_published_file_is_the_schema():
    on_disk = json.loads((DOCS / "report.schema.json").read_text(encoding="utf-8"))
    assert on_disk == report_json_schema(), (
        "docs/report.schema.json is stale: python -m optim.report_schema > "
        "docs/report.schema.json")
    assert on_disk["$schema"].endswith("2020-12/schema")


def test_json_type_maps_annotations_to_what_to_dict_writes():
    assert json_type(float) == float | None
    assert json_type(int) is int
    assert json_type(tuple[str, ...]) == list[str]
    assert json_type(dict[str, float]) == dict[str, float | None]
    assert json_type(result.PolishInfo | None).__args__[0].__name__ == "PolishInfo"
    assert json_type(complex) is Any
