"""Request size limits, answered with a 413 problem before the body is read into the app.

Uploads (``POST /runs``) may be as large as ``HITCHFIT_MAX_UPLOAD_MB``; every other body is JSON
and small. A declared ``Content-Length`` over the limit is refused without reading a byte; a body
that streams past it (chunked) is cut off as soon as it does.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.problems import problem_response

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

    def _limit(self, scope: Scope) -> tuple[int, str, str]:
        """``(bytes, what the limit is, its name)`` for the request of ``scope``."""
        if scope.get("method") == "POST" and scope.get("path", "").rstrip("/") == "/runs":
            return self.upload_limit, (
                f"the limit of {self.upload_limit_mb:g} MB for one upload (HITCHFIT_MAX_UPLOAD_MB);"
                " upload a smaller file (fewer channels, a longer output interval) or raise "
                "the limit"), "HITCHFIT_MAX_UPLOAD_MB"
        return self.json_limit, (f"the limit of {self.json_limit // 1024} KiB for a JSON request "
                                 "body; send fewer items per request"), "json-body"

    async def _send_413(self, scope: Scope, receive: Receive, send: Send, size: int | None,
                        what: str, name: str) -> None:
        got = f"{size / 1048576:.1f} MB" if size is not None else "larger than allowed"
        response = problem_response(
            413, f"the request body is {got}, over {what}", kind="too-large",
            title="Content Too Large", instance=scope.get("path"),
            headers={"connection": "close"},
            limit=name)
        await response(scope, receive, send)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit, what, name = self._limit(scope)
        declared = None
        for key, value in scope.get("headers", []):
            if key == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
        if declared is not None and declared > limit:
            await self._send_413(scope, receive, send, declared, what, name)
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
                    await self._send_413(scope, receive, send, None, what, name)
                return
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except _TooLarge:
            if not started:
                started = True
                await self._send_413(scope, receive, send, None, what, name)
        except Exception:
            if not exceeded:
                raise
            if not started:
                await self._send_413(scope, receive, send, None, what, name)
