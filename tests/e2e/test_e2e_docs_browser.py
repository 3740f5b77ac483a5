"""The service in headless Chromium with the network blocked: ``/docs`` and ``/redoc`` list every
route; a fit's HTML report shows its images.

Chromium resolves no host name but 127.0.0.1 and sends everything else to a proxy that is not
there, so a page that needs a CDN stays blank (the control test shows it does). Without Chromium
the tests skip, unless ``HITCHFIT_REQUIRE_BROWSER=1`` (CI), where they fail.
"""

from __future__ import annotations

import contextlib
import html.parser
import os
import signal
import subprocess
from pathlib import Path

import httpx
import pytest
from cdp import BLOCKED_NETWORK, Browser
from service_helpers import require_tool, wait_for_fit

from app.docs_pages import ASSETS, ASSETS_URL, assets_dir

pytestmark = pytest.mark.e2e

METHODS = {"get", "put", "post", "delete", "patch", "head", "options"}


def chromium() -> str:
    return require_tool(("chromium", "chromium-browser"), "headless Chromium (Debian package "
                        "'chromium') is not installed", "HITCHFIT_REQUIRE_BROWSER")


def render(url: str, profile: Path, timeout_s: float = 120.0) -> str:
    """The DOM of ``url`` after its scripts ran (virtual time), in a fresh profile."""
    args = [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
            "--no-first-run", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", f"--user-data-dir={profile}", *BLOCKED_NETWORK,
            "--virtual-time-budget=20000", "--dump-dom", url]
    profile.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # the browser we started and its helpers
        proc.communicate()
        pytest.fail(f"chromium did not render {url} within {timeout_s} s")
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)  # helpers left over after the main process
    assert proc.returncode == 0, err.decode(errors="replace")[-2000:]
    return out.decode()


class Operations(html.parser.HTMLParser):
    """(METHOD, path) pairs as Swagger UI (``opblock-summary-method`` + ``data-path``) and ReDoc
    (``http-verb`` span, then a span with the path) render them; also the title and favicon."""

    def __init__(self) -> None:
        super().__init__()
        self.found: list[tuple[str, str]] = []
        self.title = ""
        self.icons: list[str] = []
        self._method: str | None = None
        self._capture: str | None = None  # "method", "path" or "title"
        self._text = ""

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        classes = (a.get("class") or "").split()
        if tag == "link" and "icon" in (a.get("rel") or ""):
            self.icons.append(a.get("href") or "")
        if tag == "title":
            self._capture, self._text = "title", ""
        elif "opblock-summary-method" in classes or "http-verb" in classes:
            self._capture, self._text = "method", ""
        elif "data-path" in a and self._method:
            self.found.append((self._method, a["data-path"]))
            self._method = None
        elif tag == "span" and self._method and self._capture is None:
            self._capture, self._text = "path", ""

    def handle_data(self, data):
        if self._capture:
            self._text += data

    def handle_endtag(self, tag):
        if self._capture == "title" and tag == "title":
            self.title, self._capture = self._text.strip(), None
        elif self._capture == "method":
            text = self._text.strip().lower()
            self._method = text.upper() if text in METHODS else None
            self._capture = None
        elif self._capture == "path":
            if self._text.strip().startswith("/"):
                self.found.append((self._method, self._text.strip()))
            self._method, self._capture = None, None


def parse(dom: str) -> Operations:
    parser = Operations()
    parser.feed(dom)
    return parser


def api_routes(url: str) -> set[tuple[str, str]]:
    doc = httpx.get(f"{url}/openapi.json", timeout=30).json()
    return {(m.upper(), path) for path, item in doc["paths"].items() for m in item if m in METHODS}


@pytest.mark.parametrize("api_key", [None, "docs-test-key"], ids=["open", "api-key"])
def test_docs_and_redoc_list_every_route_offline(start_server, tmp_path, api_key):
    chromium()
    server = start_server(**({"HITCHFIT_API_KEY": api_key} if api_key else {}))
    routes = api_routes(server.url)
    assert {("POST", "/runs"), ("GET", "/fits/{fit_id}/report"), ("GET", "/health")} <= routes
    assert len(routes) >= 15

    swagger = parse(render(f"{server.url}/docs", tmp_path / "profile-docs"))
    assert set(swagger.found) == routes
    assert len(swagger.found) == len(routes)  # each once
    assert swagger.title == "hitchfit - Swagger UI"
    assert swagger.icons == [f"{ASSETS_URL}/favicon.png"]

    redoc = parse(render(f"{server.url}/redoc", tmp_path / "profile-redoc"))
    assert set(redoc.found) == routes
    assert redoc.title == "hitchfit - ReDoc"
    assert redoc.icons == [f"{ASSETS_URL}/favicon.png"]

    # what the pages loaded are the files installed with fastapi-offline
    for name in ASSETS:
        r = httpx.get(f"{server.url}{ASSETS_URL}/{name}", timeout=30)
        assert r.status_code == 200
        assert r.content == (assets_dir() / name).read_bytes()


def test_control_a_cdn_page_stays_blank_with_the_network_blocked(start_server, tmp_path):
    """FastAPI's own page (scripts from a CDN) under the same flags: nothing renders, so the
    test above shows the pages work offline, not that the machine happens to be online."""
    from fastapi.openapi.docs import get_swagger_ui_html

    chromium()
    server = start_server()
    page = tmp_path / "cdn-docs.html"
    page.write_bytes(get_swagger_ui_html(openapi_url=f"{server.url}/openapi.json",
                                         title="cdn").body)
    dom = render(page.as_uri(), tmp_path / "profile-cdn")
    assert 'id="swagger-ui"' in dom
    assert parse(dom).found == []
    assert "swagger-ui-wrap" not in dom and "information-container" not in dom


# -- a fit's HTML report: its images load ----------------------------------------------------------

IMAGES_LOADED = """(async () => {
  const images = Array.from(document.images);
  for (const img of images) img.loading = "eager";  // the report defers them below the fold
  const settled = images.map(img => img.complete ? null
                                  : new Promise(done => { img.onload = img.onerror = done; }));
  await Promise.race([Promise.all(settled), new Promise(done => setTimeout(done, 20000))]);
  return images.map(img => [img.getAttribute("src"), img.naturalWidth]);
})()"""


def _fitted_report_url(server, reference_dir, headers) -> str:
    with server.client(headers=headers) as http:
        ids = []
        for name in ("BR20060", "BR20080", "BR20100"):
            path = reference_dir / f"{name}.csv"
            r = http.post("/runs", files=[("files", (path.name, path.read_bytes(), "text/csv"))])
            assert r.status_code == 201, r.text
            ids.append(r.json()["id"])
        r = http.post("/fits", json={"run_ids": ids, "cross_validate": False, "compare": [],
                                     "pso": {"particles": 12, "iterations": 30, "restarts": 1}})
        assert r.status_code == 202, r.text
        fit = wait_for_fit(http, r.json()["id"], timeout_s=300)
        assert fit["status"] == "succeeded", fit
        assert len(fit["links"]["plots"]) >= 3
    return f"{server.url}/fits/{fit['id']}/report?format=html"


@pytest.mark.slow
@pytest.mark.parametrize("api_key", [
    None,
    # with a key, the report's <img> requests carry no X-API-Key: the served page signs them
    "report-test-key",
], ids=["open", "api-key"])
def test_html_report_images_load(start_server, reference_dir, tmp_path, api_key):
    executable = chromium()
    server = start_server(**({"HITCHFIT_API_KEY": api_key} if api_key else {}))
    headers = {"X-API-Key": api_key} if api_key else {}
    url = _fitted_report_url(server, reference_dir, headers)
    browser = Browser(executable, tmp_path / "profile-report")
    try:
        browser.open(url, page_headers=headers)
        assert browser.evaluate("document.title").startswith("hitchfit")
        images = browser.evaluate(IMAGES_LOADED)
    finally:
        browser.close()
    assert len(images) >= 3
    assert [src for src, width in images if not width] == []
