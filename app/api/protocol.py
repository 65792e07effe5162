"""The HTTP protocol ``procab serve`` runs: uvicorn's (httptools) with a deadline for each request's head.

uvicorn closes idle keep-alive connections, and ``RequestLimits`` bounds how long a *body* may take, but
nothing bounds the request line and headers: uvicorn cancels its keep-alive timer at a request's first byte
and arms no other until the headers are complete, so a client that sends a header byte every few seconds
(or connects and sends nothing) holds its connection — and a slot of ``--limit-concurrency`` — for ever.
Here every request's head must be complete within ``HEADER_TIMEOUT_S`` of its connection opening (for the
first request) or of its first byte (for later ones on a kept-alive connection); otherwise the server answers
408 problem+json and closes the connection. The deadline is read from ``PROCAB_HEADER_TIMEOUT_S`` in each
worker process (uvicorn builds protocols itself, with no arguments of ours).
"""

from __future__ import annotations

import asyncio
import functools
import json
import os

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

#: default seconds a request's line and headers may take (``PROCAB_HEADER_TIMEOUT_S``)
HEADER_TIMEOUT_S = 10.0


@functools.cache
def header_timeout_s() -> float:
    """The deadline for a request's head, from ``PROCAB_HEADER_TIMEOUT_S`` (default ``HEADER_TIMEOUT_S``;
    ``procab serve`` has validated it with the other settings), read once per process."""
    return float(os.environ.get("PROCAB_HEADER_TIMEOUT_S", HEADER_TIMEOUT_S))


def _timeout_response(seconds: float) -> bytes:
    body = json.dumps(
        {
            "type": "about:blank",
            "title": "Request Timeout",
            "status": 408,
            "code": "RequestTimeout",
            "detail": f"the request line and headers did not arrive within {seconds:g} s",
        }
    ).encode()
    head = (
        "HTTP/1.1 408 Request Timeout\r\ncontent-type: application/problem+json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    )
    return head.encode("latin-1") + body


#: a coalesced write goes out at once past this many bytes instead of waiting for the loop's next turn
COALESCE_MAX_BYTES = 65_536


class CoalescingTransport:
    """A transport whose writes within one turn of the event loop leave as one ``write``: uvicorn writes an
    answer's head and its body separately, and on loopback each write is a send that wakes the reader — the
    client woke twice per answer, once for a head without its body. Everything else is the transport's own;
    ``close`` sends what is pending first, ``abort`` drops it."""

    def __init__(self, transport: asyncio.Transport, loop: asyncio.AbstractEventLoop) -> None:
        self._transport, self._loop = transport, loop
        self._pending: list[bytes] = []
        self._size = 0

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if not self._pending:
            self._loop.call_soon(self.flush)
        self._pending.append(bytes(data))
        self._size += len(data)
        if self._size > COALESCE_MAX_BYTES:
            self.flush()

    def flush(self) -> None:
        if self._pending:
            data = self._pending[0] if len(self._pending) == 1 else b"".join(self._pending)
            self._pending.clear()
            self._size = 0
            if not self._transport.is_closing():
                self._transport.write(data)

    def close(self) -> None:
        self.flush()
        self._transport.close()

    def abort(self) -> None:
        self._pending.clear()
        self._size = 0
        self._transport.abort()

    def __getattr__(self, name: str) -> object:
        return getattr(self._transport, name)


class HeaderDeadlineProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol, with a deadline on each request's head (see the module), writing through a
    ``CoalescingTransport``."""

    _head_deadline: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self.transport = CoalescingTransport(transport, self.loop)  # type: ignore[assignment]
        self._arm_head_deadline()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_deadline()
        super().connection_lost(exc)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._head_deadline is None:  # a later request on a kept-alive connection: its own deadline
            self._arm_head_deadline()

    def on_headers_complete(self) -> None:
        self._cancel_head_deadline()
        super().on_headers_complete()

    def _arm_head_deadline(self) -> None:
        seconds = header_timeout_s()
        self._head_deadline = self.loop.call_later(seconds, self._head_timed_out, seconds)

    def _cancel_head_deadline(self) -> None:
        if self._head_deadline is not None:
            self._head_deadline.cancel()
            self._head_deadline = None

    def _head_timed_out(self, seconds: float) -> None:
        self._head_deadline = None
        if not self.transport.is_closing():
            self.transport.write(_timeout_response(seconds))
            self.transport.close()
