"""Signed plot links of the HTML report on a server with an API key (app/signing.py)."""

from __future__ import annotations

import re

import pytest
from service_helpers import upload, wait_for_fit

from app.signing import LINK_TTL_S, sign_report_links, valid_plot_signature

KEY = "signing-test-key"
PAGE = '<p><img src="plots/fit_BR10060.png" alt="a"></p><img src="plots/x.svg" alt="b">'


def _query(html: str) -> list[tuple[str, str, str]]:
    return re.findall(r'src="plots/([^"?]+)\?exp=(\d+)&amp;sig=([0-9a-f]+)"', html)


def test_every_image_link_is_signed_for_its_own_path():
    signed = sign_report_links(PAGE, "f1", KEY, now=1000.0)
    links = _query(signed)
    assert [name for name, _, _ in links] == ["fit_BR10060.png", "x.svg"]
    for name, exp, sig in links:
        assert int(exp) == 1000 + LINK_TTL_S
        assert valid_plot_signature(KEY, f"/fits/f1/plots/{name}", exp, sig, now=1000.0)
        # another fit, another plot, another key, too late, or a tampered expiry: refused
        assert not valid_plot_signature(KEY, f"/fits/f2/plots/{name}", exp, sig, now=1000.0)
        assert not valid_plot_signature("other-key", f"/fits/f1/plots/{name}", exp, sig, now=1000.0)
        assert not valid_plot_signature(KEY, f"/fits/f1/plots/{name}", exp, sig,
                                        now=1001.0 + LINK_TTL_S)
        assert not valid_plot_signature(KEY, f"/fits/f1/plots/{name}", str(int(exp) + 1), sig,
                                        now=1000.0)
    name, exp, sig = links[0]
    assert not valid_plot_signature(KEY, "/fits/f1/report", exp, sig, now=1000.0)
    assert not valid_plot_signature(KEY, f"/fits/f1/plots/{name}", None, sig)
    assert not valid_plot_signature(KEY, f"/fits/f1/plots/{name}", "-5", sig)


@pytest.mark.slow
def test_report_served_with_a_key_signs_links_that_open_its_plots_only(make_client, run_files):
    client = make_client(api_key=KEY)
    client.headers["X-API-Key"] = KEY
    ids = []
    for speed in (60, 80, 100):
        r = upload(client, run_files(f"BR10{speed:03d}", 10000, speed, seed=speed))
        assert r.status_code in (200, 201), r.text
        ids.append(r.json()["id"])
    r = client.post("/fits", json={"run_ids": ids, "compare": [], "cross_validate": False,
                                   "pso": {"particles": 12, "iterations": 20, "restarts": 1}})
    assert r.status_code == 202, r.text
    fit_id = r.json()["id"]
    assert wait_for_fit(client, fit_id)["status"] == "succeeded"
    html = client.get(f"/fits/{fit_id}/report", params={"format": "html"}).text
    links = _query(html)
    assert links and 'src="plots/' not in re.sub(r'src="plots/[^"]+\?exp=', "", html)
    del client.headers["X-API-Key"]
    for name, exp, sig in links:
        resp = client.get(f"/fits/{fit_id}/plots/{name}", params={"exp": exp, "sig": sig})
        assert resp.status_code == 200 and resp.content.startswith(b"\x89PNG")
    name, exp, sig = links[0]
    # without a signature, with a changed one, or on another route: still the key's 401
    assert client.get(f"/fits/{fit_id}/plots/{name}").status_code == 401
    bad = sig[:-1] + ("0" if sig[-1] != "0" else "1")
    assert client.get(f"/fits/{fit_id}/plots/{name}",
                      params={"exp": exp, "sig": bad}).status_code == 401
    assert client.get(f"/fits/{fit_id}/report", params={"exp": exp, "sig": sig}).status_code == 401
    assert client.delete(f"/fits/{fit_id}/plots/{name}",
                         params={"exp": exp, "sig": sig}).status_code in (401, 405)
