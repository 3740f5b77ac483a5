"""Headless Chromium driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``).

For what ``--dump-dom`` cannot tell (whether an image loaded): the protocol's messages are JSON
separated by NUL bytes, the browser reads them from its fd 3 and answers on its fd 4, so the
standard library is enough (no websocket client, no browser download of a driver package).
The network is blocked as in the docs tests: no host resolves but 127.0.0.1, and everything else
goes to a proxy that is not there.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

BLOCKED_NETWORK = [
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
    "--proxy-server=http://127.0.0.1:9",  # the discard port: nothing answers there
]


class Browser:
    """One headless Chromium with a fresh profile and one page; :meth:`close` ends it."""

    def __init__(self, executable: str, profile: Path, timeout_s: float = 60.0):
        profile.mkdir(parents=True, exist_ok=True)
        self.timeout_s = timeout_s
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()

        def wire() -> None:  # in the child: the protocol's fds are 3 (in) and 4 (out)
            os.dup2(to_browser_r, 3)
            os.dup2(from_browser_w, 4)

        self.proc = subprocess.Popen(
            [executable, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
             "--no-first-run", "--disable-background-networking", "--disable-component-update",
             "--disable-sync", f"--user-data-dir={profile}", *BLOCKED_NETWORK,
             "--window-size=1280,4000", "--remote-debugging-pipe", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            # close_fds would run after wire() and close 3 and 4 again; Python's own fds are not
            # inheritable (PEP 446), so nothing else leaks into the browser
            preexec_fn=wire, close_fds=False, start_new_session=True)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer = b""
        self._next_id = 0
        self.events: list[dict[str, Any]] = []
        self._page_headers: dict[str, str] = {}
        page = next(t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", targetId=page["targetId"],
                                 flatten=True)["sessionId"]
        self.call("Page.enable", session=True)

    def _read(self, deadline: float) -> dict[str, Any]:
        while b"\0" not in self._buffer:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_browser], [], [], left)[0]:
                raise TimeoutError("no answer from chromium")
            chunk = os.read(self._from_browser, 1 << 16)
            if not chunk:
                raise RuntimeError(f"chromium exited ({self.proc.poll()})")
            self._buffer += chunk
        message, self._buffer = self._buffer.split(b"\0", 1)
        event = json.loads(message)
        if event.get("method") == "Fetch.requestPaused":
            self._add_page_headers(event["params"])
        return event

    def _add_page_headers(self, paused: dict[str, Any]) -> None:
        # answered at once, without waiting: the navigation that paused is what a caller awaits
        headers = [{"name": k, "value": v} for k, v in paused["request"]["headers"].items()]
        if paused.get("resourceType") == "Document":
            headers += [{"name": k, "value": v} for k, v in self._page_headers.items()]
        self._next_id += 1
        message = {"id": self._next_id, "method": "Fetch.continueRequest", "sessionId": self.session,
                   "params": {"requestId": paused["requestId"], "headers": headers}}
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")

    def call(self, method: str, session: bool = False, **params: Any) -> dict[str, Any]:
        self._next_id += 1
        my_id = self._next_id
        message: dict[str, Any] = {"id": my_id, "method": method, "params": params}
        if session:
            message["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + self.timeout_s
        while True:
            reply = self._read(deadline)
            if reply.get("id") == my_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def wait_event(self, method: str) -> dict[str, Any]:
        deadline = time.monotonic() + self.timeout_s
        for i, event in enumerate(self.events):
            if event.get("method") == method:
                return self.events.pop(i)
        while True:
            event = self._read(deadline)
            if event.get("method") == method:
                return event
            self.events.append(event)

    def open(self, url: str, page_headers: dict[str, str] | None = None) -> None:
        """Navigate and wait for the load event.

        ``page_headers`` are sent with the page's own request only, not with the images, scripts
        and styles it loads: what a browser does with a header it cannot attach to ``<img>``.
        """
        self.events.clear()
        self._page_headers = dict(page_headers or {})
        if page_headers:
            self.call("Fetch.enable", session=True, patterns=[{"urlPattern": "*"}])
        self.call("Page.navigate", session=True, url=url)
        self.wait_event("Page.loadEventFired")

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression (promises awaited)."""
        result = self.call("Runtime.evaluate", session=True, expression=expression,
                           awaitPromise=True, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"JavaScript failed: {result['exceptionDetails']}")
        return result["result"].get("value")

    def close(self) -> None:
        with contextlib.suppress(OSError, RuntimeError, TimeoutError):
            self.call("Browser.close")
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=10)
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)  # the browser we started and its helpers
        self.proc.wait()
        for fd in (self._to_browser, self._from_browser):
            with contextlib.suppress(OSError):
                os.close(fd)
