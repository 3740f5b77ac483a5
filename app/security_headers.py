"""Response headers that keep browsers from reading hitchfit's answers as something else.

Every response gets ``X-Content-Type-Options: nosniff``, so a CSV or a plot is never sniffed into
HTML or script. HTML pages get a ``Content-Security-Policy``: the fit report (no script; plots
from this server or embedded as ``data:``; its one inline style sheet), and the docs pages,
whose scripts, style sheet and favicon this server hosts itself (see :mod:`app.docs_pages`);
their inline start-up script is allowed by its hash, computed from the page as sent, so the
policy follows the page when FastAPI changes it. Downloads name their file with
:func:`content_disposition`. See ``docs/serving.md``.
"""

from __future__ import annotations

import base64
import hashlib
import re

from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = [
    "DOCS_POLICY",
    "REPORT_POLICY",
    "SecurityHeaders",
    "content_disposition",
    "docs_policy",
    "safe_file_name",
]

REPORT_POLICY = ("default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'; "
                 "base-uri 'none'; form-action 'none'; frame-ancestors 'self'")
"""The HTML report's policy: no script at all, images from here or embedded."""

DOCS_POLICY = ("default-src 'none'; script-src 'self'{hashes}; style-src 'self' 'unsafe-inline'; "
               "img-src 'self' data:; font-src 'self' data:; connect-src 'self'; "
               "worker-src 'self' blob:; base-uri 'self'; form-action 'self'; "
               "frame-ancestors 'self'")
"""The docs pages' policy; ``{hashes}`` becomes the hashes of the page's inline scripts. Swagger
UI and ReDoc set styles from script (hence ``'unsafe-inline'`` for styles only), ReDoc runs a
worker from a ``blob:`` URL, and both fetch the OpenAPI document from this server."""

_INLINE_SCRIPT = re.compile(rb"<script(?![^>]*\bsrc=)[^>]*>(.*?)</script>", re.S | re.I)
_UNSAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


def docs_policy(page: bytes) -> str:
    """:data:`DOCS_POLICY` allowing exactly the inline scripts of ``page``."""
    hashes = "".join(
        f" 'sha256-{base64.b64encode(hashlib.sha256(body).digest()).decode()}'"
        for body in _INLINE_SCRIPT.findall(page))
    return DOCS_POLICY.format(hashes=hashes)


def safe_file_name(name: str, *, fallback: str = "download") -> str:
    """``name`` reduced to letters, digits, ``.``, ``_`` and ``-`` (no path, no quotes)."""
    cleaned = _UNSAFE_NAME.sub("_", name).strip("._")[:150]
    return cleaned or fallback


def content_disposition(name: str, *, inline: bool = True) -> str:
    """A ``Content-Disposition`` value naming the file ``name`` (made safe first)."""
    return f'{"inline" if inline else "attachment"}; filename="{safe_file_name(name)}"'


class SecurityHeaders:
    """ASGI middleware: ``nosniff`` on every response, a policy on every HTML page.

    Parameters
    ----------
    app
        The wrapped application.
    docs_paths
        Paths of the docs pages (their policy hashes their inline scripts, so their body is
        read); every other HTML page gets :data:`REPORT_POLICY`.
    """

    def __init__(self, app: ASGIApp, *, docs_paths: tuple[str, ...] = ("/docs", "/redoc", "/docs/oauth2-redirect")):
        self.app = app
        self.docs_paths = set(docs_paths)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        is_docs = scope.get("path") in self.docs_paths
        start: list[Message] = []
        body: list[bytes] = []

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                headers["X-Content-Type-Options"] = "nosniff"
                html = headers.get("content-type", "").startswith("text/html")
                if html and is_docs:
                    start.append(message)  # the policy needs the page: hold the start back
                    return
                svg = headers.get("content-type", "").startswith("image/svg")
                if (html or svg) and "content-security-policy" not in headers:
                    headers["Content-Security-Policy"] = REPORT_POLICY
                await send(message)
                return
            if message["type"] == "http.response.body" and start:
                body.append(message.get("body", b""))
                if message.get("more_body"):
                    return
                page = b"".join(body)
                headers = MutableHeaders(scope=start[0])
                headers["Content-Security-Policy"] = docs_policy(page)
                await send(start.pop())
                await send({"type": "http.response.body", "body": page})
                return
            await send(message)

        await self.app(scope, receive, send_wrapper)

