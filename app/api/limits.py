"""What every request must satisfy before a handler sees it (a plain ASGI middleware, in front of FastAPI),
and the per-key request rate (``RateLimiter``, applied once the key is known):

- a body of at most ``max_body_bytes`` (``path_limits`` may set another for a path: ``/v1/match`` takes long
  traces) (413 ``BodyTooLarge``), refused from its Content-Length before a byte
  is read, or as soon as a streamed body passes the limit — never buffered beyond it — and all of it within
  ``body_timeout_s`` (408 ``RequestTimeout``: a client trickling its body does not hold a connection);
- a body, when there is one, sent as JSON (415 ``UnsupportedMediaType``);
- no NUL character anywhere — path, query or body (400 ``InvalidValue``): PostgreSQL cannot store one in a
  text column, and no name, id or key of procab has one.
"""

from __future__ import annotations

import asyncio
import threading
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.errors import problem

#: the default body limit: a 10,000-point prediction request is ~0.5 MB of JSON
MAX_BODY_BYTES = 1_048_576
_WITH_BODY = {"POST", "PUT", "PATCH"}


class RequestLimits:
    def __init__(
        self,
        app: ASGIApp,
        max_body_bytes: int = MAX_BODY_BYTES,
        body_timeout_s: float = 30.0,
        path_limits: dict[str, int] | None = None,
    ) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s
        self.path_limits = dict(path_limits or {})  # a larger (or smaller) body limit for some paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        limit = self.path_limits.get(path, self.max_body_bytes)
        raw_path = scope.get("raw_path") or path.encode()
        if "\x00" in path or b"%00" in raw_path or b"%00" in scope.get("query_string", b""):
            await self._refuse(scope, receive, send, 400, "InvalidValue", "the URL holds a NUL character (%00)")
            return
        headers = {name.lower(): value for name, value in scope.get("headers", [])}
        declared = headers.get(b"content-length")
        if declared is not None:
            try:
                length = int(declared)
            except ValueError:
                await self._refuse(scope, receive, send, 400, "InvalidValue", "Content-Length is not a number")
                return
            if length > limit:
                await self._too_large(scope, receive, send, limit)
                return
        if scope.get("method") not in _WITH_BODY:
            await self.app(scope, receive, send)
            return
        chunks: list[bytes] = []
        size = 0
        deadline = asyncio.get_running_loop().time() + self.body_timeout_s
        while True:
            try:
                async with asyncio.timeout_at(deadline):  # no task per message, as wait_for would make
                    message = await receive()
            except TimeoutError:
                detail = f"the body did not arrive within {self.body_timeout_s:g} s"
                await self._refuse(scope, receive, send, 408, "RequestTimeout", detail)
                return
            if message["type"] == "http.disconnect":
                return
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                await self._too_large(scope, receive, send, limit)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        body = b"".join(chunks)
        if body.strip():
            media = headers.get(b"content-type", b"").split(b";")[0].strip().lower()
            if media != b"application/json" and not media.endswith(b"+json"):
                shown = media.decode("latin-1") or "none"
                detail = f"send the body as application/json (Content-Type was {shown})"
                await self._refuse(scope, receive, send, 415, "UnsupportedMediaType", detail)
                return
            if b"\x00" in body or b"\\u0000" in body:
                await self._refuse(scope, receive, send, 400, "InvalidValue", "the body holds a NUL character")
                return
        await self.app(scope, replay_body(body, receive), send)

    async def _too_large(self, scope: Scope, receive: Receive, send: Send, limit: int) -> None:
        detail = f"the body is larger than {limit:,} bytes"
        await self._refuse(scope, receive, send, 413, "BodyTooLarge", detail)

    @staticmethod
    async def _refuse(scope: Scope, receive: Receive, send: Send, status: int, code: str, detail: str) -> None:
        response = problem(status, code, detail, instance=scope.get("path"))
        if status in (408, 413):  # the rest of the body is not read: the connection cannot be reused
            response.headers["connection"] = "close"
        await response(scope, receive, send)


def replay_body(body: bytes, receive: Receive) -> Receive:
    """A ``receive`` that hands the whole ``body`` over in its first message, then defers to ``receive``."""
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if sent:
            return await receive()
        sent = True
        return {"type": "http.request", "body": body, "more_body": False}

    return replay


class RateLimiter:
    """A token bucket per API key, in this process: ``rate`` requests per second on average and bursts of
    ``burst``. ``take`` answers 0 when a request may go ahead, else the seconds until it may (for a 429's
    Retry-After). Under ``procab serve --workers N`` each process keeps its own buckets."""

    def __init__(self, rate: float, burst: float) -> None:
        self.rate, self.burst = rate, burst
        self._buckets: dict[int, tuple[float, float]] = {}  # key id → (tokens, when)
        self._lock = threading.Lock()

    def take(self, key: int, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        with self._lock:
            tokens, when = self._buckets.get(key, (self.burst, now))
            tokens = min(self.burst, tokens + (now - when) * self.rate)
            if tokens >= 1.0:
                self._buckets[key] = (tokens - 1.0, now)
                return 0.0
            self._buckets[key] = (tokens, now)
            if len(self._buckets) > 100_000:  # keys long idle are full again: forget them
                self._buckets = {k: v for k, v in self._buckets.items() if now - v[1] < self.burst / self.rate}
            return (1.0 - tokens) / self.rate
