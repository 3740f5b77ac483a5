"""Plots on demand against a real ``hitchfit serve``: a fit succeeds with no plot drawn, the HTML
report's images resolve (each drawn on its request), two requests at once for one plot draw it
once, and a plot whose cached file is lost is drawn again, the same."""

from __future__ import annotations

import re
import threading
from urllib.parse import urljoin

import pytest
from service_helpers import wait_for_fit, write_synthetic

pytestmark = pytest.mark.e2e

QUICK = {"pso": {"particles": 12, "iterations": 20, "restarts": 1, "seed": 5},
         "cross_validate": False, "compare": []}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def fitted(start_server, tmp_path):
    """A server and one succeeded fit of three runs: (server, fit)."""
    server = start_server()
    with server.client() as http:
        ids = []
        for speed in (60, 80, 100):
            (path,) = write_synthetic(tmp_path / "runs", f"BR10{speed:03d}", 10000, speed,
                                      seed=speed)
            r = http.post("/runs", files={"files": (path.name, path.read_bytes())})
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        r = http.post("/fits", json={"run_ids": ids, **QUICK})
        assert r.status_code == 202, r.text
        fit = wait_for_fit(http, r.json()["id"])
    assert fit["status"] == "succeeded", fit["error"]
    return server, fit


def _drawn(response) -> bool:
    return response.headers.get("server-timing", "").startswith("draw;dur=")


def test_the_html_reports_images_resolve_each_drawn_on_its_request(fitted):
    server, fit = fitted
    fit_dir = server.data_dir / "fits" / fit["id"]
    assert not (fit_dir / "plots").exists()  # succeeded with nothing drawn
    links = fit["links"]["plots"]
    names = {u.rsplit("/", 1)[-1] for u in links}
    assert {"fit_BR10060.png", "fit_BR10060.svg", "convergence_10000kg.png", "coefficients.png",
            "peaks_vs_speed.png", "load_transfer_BR10100.svg"} <= names
    with server.client() as http:
        page_url = f"/fits/{fit['id']}/report?format=html"
        html = http.get(page_url)
        assert html.status_code == 200
        sources = re.findall(r'<img[^>]*\bsrc="([^"]+)"', html.text)
        # every PNG of links.plots is on the page
        assert {s.rsplit("/", 1)[-1] for s in sources} == {n for n in names if n.endswith(".png")}
        for src in sources:
            url = urljoin(f"{server.url}{page_url}", src)
            r = http.get(url)
            assert r.status_code == 200, (src, r.text)
            assert r.headers["content-type"] == "image/png" and r.content.startswith(PNG_MAGIC)
            assert _drawn(r), src
            again = http.get(url)
            assert not _drawn(again) and again.content == r.content  # served from the cache
    assert sorted(p.name for p in (fit_dir / "plots").iterdir()) == sorted(
        s.rsplit("/", 1)[-1] for s in sources)
    assert "Traceback" not in server.log()


def test_two_requests_at_once_draw_a_plot_once(fitted):
    server, fit = fitted
    url = next(u for u in fit["links"]["plots"] if u.endswith("/coefficients.svg"))
    for round_ in range(3):  # three fresh plots: the two requests really meet
        target = url.replace("coefficients.svg", ("coefficients.svg", "fit_BR10080.png",
                                                  "load_transfer_BR10060.png")[round_])
        barrier = threading.Barrier(2)
        answers = []

        def get(target=target, barrier=barrier, answers=answers):
            with server.client() as http:
                barrier.wait()
                answers.append(http.get(target))

        threads = [threading.Thread(target=get) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert [a.status_code for a in answers] == [200, 200]
        assert answers[0].content == answers[1].content
        assert sum(_drawn(a) for a in answers) == 1, [a.headers for a in answers]
    plots = server.data_dir / "fits" / fit["id"] / "plots"
    assert not [p for p in plots.iterdir() if ".partial-" in p.name]


def test_a_lost_plot_is_drawn_again_and_lost_plot_data_is_a_clear_404(fitted):
    server, fit = fitted
    fit_dir = server.data_dir / "fits" / fit["id"]
    url = f"/fits/{fit['id']}/plots/fit_BR10100.png"
    with server.client() as http:
        first = http.get(url)
        assert first.status_code == 200 and _drawn(first)
        (fit_dir / "plots" / "fit_BR10100.png").unlink()  # the cache lost it
        again = http.get(url)
        assert again.status_code == 200 and _drawn(again) and again.content == first.content
        assert (fit_dir / "plots" / "fit_BR10100.png").is_file()

        (fit_dir / "plot-data.npz").unlink()
        kept = http.get(url)  # drawn before: still served
        assert kept.status_code == 200 and kept.content == first.content
        lost = http.get(f"/fits/{fit['id']}/plots/fit_BR10060.png")
        assert lost.status_code == 404
        assert lost.headers["content-type"] == "application/problem+json"
        detail = lost.json()["detail"]
        assert "fit_BR10060.png" in detail and "gone" in detail and "fit again" in detail
        unknown = http.get(f"/fits/{fit['id']}/plots/fit_nope.png")
        assert unknown.status_code == 404 and "fit_BR10060.png" in unknown.json()["detail"]
        # the fit itself is unharmed
        assert http.get(f"/fits/{fit['id']}/report").status_code == 200
    assert "Traceback" not in server.log()
