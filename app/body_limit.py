"""Request size limits, answered with a 413 problem before the body is read into the app.

Uploads (``POST /runs``) may be as large as ``HITCHFIT_MAX_UPLOAD_MB``; every other body is JSON
and small. A declared ``Content-Length`` over the limit is refused without reading a byte; a body
that streams past it (chunked) is cut off as soon as it does.
"""

from __future__ import annotations

import json

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.problems import PROBLEM_MEDIA_TYPE, TYPE_PREFIX

__all__ = ["BodySizeLimit"]

JSON_BODY_LIMIT = 1024 * 1024


class _TooLarge(Exception):
    pass


class BodySizeLimit:
    def __init__(self, app: ASGIApp, *, upload_limit: int, upload_limit_mb: float,
                 json_limit: int = JSON_BODY_LIMIT):
        self.app = app
        self.upload_limit = upload_limit
        self.upload_limit_mb = upload_limit_mb
        self.json_limit = json_limit

    def _limit(self, scope: Scope) -> tuple[int, str]:
        if scope.get("method") == "POST" and scope.get("path", "").rstrip("/") == "/runs":
            return self.upload_limit, (
                f"the limit of {self.upload_limit_mb:g} MB for one upload (HITCHFIT_MAX_UPLOAD_MB);"
                " upload a smaller file (fewer channels, a longer output interval) or raise "
                "the limit")
        return self.json_limit, (f"the limit of {self.json_limit // 1024} KiB for a JSON request "
                                 "body; send fewer items per request")

    async def _send_413(self, scope: Scope, send: Send, size: int | None, what: str) -> None:
        got = f"{size / 1048576:.1f} MB" if size is not None else "larger than allowed"
        body = {
            "type": f"{TYPE_PREFIX}too-large",
            "title": "Content Too Large",
            "status": 413,
            "detail": f"the request body is {got}, over {what}",
            "instance": scope.get("path"),
            "limit": "HITCHFIT_MAX_UPLOAD_MB" if "UPLOAD" in what else "json-body",
        }
        data = json.dumps(body).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                                (b"content-length", str(len(data)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": data})

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit, what = self._limit(scope)
        declared = None
        for key, value in scope.get("headers", []):
            if key == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
        if declared is not None and declared > limit:
            await self._send_413(scope, send, declared, what)
            return

        seen = 0
        exceeded = False
        started = False

        async def limited_receive() -> Message:
            nonlocal seen, exceeded
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    exceeded = True
                    raise _TooLarge
            return message

        async def guarded_send(message: Message) -> None:
            nonlocal started
            if exceeded:
                # Whatever the app made of the aborted body (a 400 or 500), the answer is 413.
                if message["type"] == "http.response.start" and not started:
                    started = True
                    await self._send_413(scope, send, None, what)
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except _TooLarge:
            if not started:
                started = True
                await self._send_413(scope, send, None, what)
        except Exception:
            if not exceeded:
                raise
            if not started:
                await self._send_413(scope, send, None, what)
