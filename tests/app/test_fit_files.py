"""A fit's files in a directory store (app/fit_files.py, app/store.py): published whole under the
fit's claim with their sha256, read back checked, damaged bytes refused naming the file, plots
kept with theirs; fits from before the sha256 rows still served."""

from __future__ import annotations

import pytest

from app import fit_store
from app.errors import StoredBytesDamaged
from app.fit_files import FitFiles, digests
from app.store import LocalStore, open_store
from app.tables import FitRow, utcnow


def _fit(factory, fit_id: str = "a" * 32) -> fit_store.ClaimedFit:
    now = utcnow()
    with factory() as session:
        session.add(FitRow(id=fit_id, status="queued", request={}, options=None, run_ids=["r1"],
                           request_sha256="0" * 64, progress=0.0, cancel_requested=False,
                           created_at=now, updated_at=now))
        session.commit()
    return fit_store.claim_next(factory, "me", lease_s=30)


def _publish(factory, files: FitFiles, claimed, contents: dict[str, bytes]) -> bool:
    part = files.partial(claimed.id)
    for rel, data in contents.items():
        (part / rel).parent.mkdir(parents=True, exist_ok=True)
        (part / rel).write_bytes(data)
    return fit_store.finish_succeeded(factory, claimed.id, claimed.attempt, report={},
                                      artifacts=sorted(contents), best_cost_rms_N=None,
                                      publish=lambda: files.publish(claimed.id, part),
                                      files=digests(part))


def test_published_files_read_back_checked_and_damage_is_refused(factory, tmp_path):
    store = open_store(tmp_path / "store")
    files = FitFiles(store)
    claimed = _fit(factory)
    assert _publish(factory, files, claimed, {"runs.csv": b"a,b\n", "report.md": b"# r\n"})
    assert files.read(factory, claimed.id, "report.md") == b"# r\n"
    assert not list((tmp_path / "store" / "fits").glob("*.partial-*"))
    (tmp_path / "store" / "fits" / claimed.id / "report.md").write_bytes(b"# changed\n")
    with pytest.raises(StoredBytesDamaged, match=f"fits/{claimed.id}/report.md") as caught:
        files.read(factory, claimed.id, "report.md")
    assert "changed" not in str(caught.value)
    assert files.read(factory, claimed.id, "report.html") is None  # never written

    # A plot kept later: read back checked, a damaged one refused too.
    files.keep(factory, claimed.id, "plots/a.png", b"png bytes")
    assert files.read(factory, claimed.id, "plots/a.png") == b"png bytes"
    files.keep(factory, claimed.id, "plots/a.png", b"png bytes")  # kept twice: one row
    store.put(f"fits/{claimed.id}/plots/a.png", b"other")
    with pytest.raises(StoredBytesDamaged):
        files.read(factory, claimed.id, "plots/a.png")


def test_a_stale_execution_publishes_nothing(factory, tmp_path):
    files = FitFiles(open_store(tmp_path / "store"))
    claimed = _fit(factory)
    stale = fit_store.ClaimedFit(claimed.id, claimed.attempt + 1)
    assert not _publish(factory, files, stale, {"runs.csv": b"a,b\n"})
    assert not (tmp_path / "store" / "fits" / claimed.id).exists()
    assert files.read(factory, claimed.id, "runs.csv") is None


def test_files_of_a_fit_from_before_the_sha256_rows_are_served_as_they_are(factory, tmp_path):
    files = FitFiles(LocalStore(tmp_path / "store"))
    legacy = tmp_path / "store" / "fits" / ("b" * 32)
    legacy.mkdir(parents=True)
    (legacy / "report.md").write_bytes(b"# old\n")
    assert files.read(factory, "b" * 32, "report.md") == b"# old\n"
    # A plot drawn for it now is kept with its sha256; the old files stay served.
    _fit(factory, "b" * 32)
    files.keep(factory, "b" * 32, "plots/p.svg", b"<svg/>")
    assert files.read(factory, "b" * 32, "report.md") == b"# old\n"
    assert files.read(factory, "b" * 32, "plots/p.svg") == b"<svg/>"


def test_local_puts_are_whole_and_keys_cannot_escape(tmp_path):
    store = LocalStore(tmp_path)
    store.put("a/b", b"x" * 1000)
    assert store.get("a/b") == b"x" * 1000 and list(store.list("a"))[0][0] == "a/b"
    assert [p.name for p in (tmp_path / "a").iterdir()] == ["b"]  # no scratch left
    for bad in ("../x", "a//b", "/etc/passwd", ""):
        with pytest.raises(ValueError, match="store key"):
            store.put(bad, b"")


def test_a_report_changed_in_the_data_directory_is_a_409_naming_it(make_client, data_dir,
                                                                   tmp_path):
    from service_helpers import upload, wait_for_fit, write_synthetic

    client = make_client()
    paths = write_synthetic(tmp_path / "in", "BR10060", 10000, 60, seed=1)
    run_id = upload(client, [(p.name, p.read_bytes()) for p in paths]).json()["id"]
    resp = client.post("/fits", json={"run_ids": [run_id], "model": "velocity", "compare": [],
                                      "cross_validate": False,
                                      "pso": {"particles": 8, "iterations": 5, "restarts": 1}})
    fit = wait_for_fit(client, resp.json()["id"])
    assert fit["status"] == "succeeded", fit
    md = data_dir / "fits" / fit["id"] / "report.md"
    assert client.get(f"/fits/{fit['id']}/report", params={"format": "md"}).text == md.read_text()
    md.write_text("# edited by hand\n")
    resp = client.get(f"/fits/{fit['id']}/report", params={"format": "md"})
    assert resp.status_code == 409 and resp.headers["content-type"] == "application/problem+json"
    problem = resp.json()
    assert problem["type"].endswith("stored-bytes-damaged") and problem["object"] == str(md)
    assert str(md) in problem["detail"] and "edited by hand" not in resp.text
