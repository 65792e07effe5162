"""A lean HTTP/1.1 keep-alive client for load generation (asyncio streams, one connection per caller).

The load generator shares the server's two cores, so what it spends per request is taken from the server:
httpx's async client costs ~1 ms of CPU per request (its pool, headers, URL objects), this one a few tens of
microseconds. It speaks exactly what the benchmark needs — requests with a JSON body or none, answers with a
Content-Length (uvicorn's JSON answers) — and is not a general client: the benchmark checks statuses and
parses only the bodies it reads.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any


class WireError(Exception):
    """The connection failed or the answer was not an HTTP/1.1 response with a Content-Length."""


class Answer:
    __slots__ = ("body", "status_code")

    def __init__(self, status_code: int, body: bytes) -> None:
        self.status_code, self.body = status_code, body

    def json(self) -> Any:
        return json.loads(self.body)


class Connection:
    """One kept-alive connection to ``host:port``; requests on it are sent one after another."""

    def __init__(self, host: str, port: int, headers: dict[str, str] | None = None) -> None:
        self.host, self.port = host, port
        extra = "".join(f"{name}: {value}\r\n" for name, value in (headers or {}).items())
        self._head_tail = f"host: {host}:{port}\r\n{extra}".encode("latin-1")
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def _open(self) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
        if self._reader is None or self._writer is None or self._writer.is_closing():
            self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        return self._reader, self._writer

    async def request(self, method: str, target: str, body: Any = None) -> Answer:
        """Send one request (``body``: JSON-encoded when given) and read its answer; one reconnect and resend
        when a kept-alive connection turns out to have been closed by the server before the request."""
        payload = b"" if body is None else json.dumps(body, separators=(",", ":")).encode()
        head = f"{method} {target} HTTP/1.1\r\n".encode("latin-1") + self._head_tail
        if body is not None:
            head += b"content-type: application/json\r\n"
        head += b"content-length: " + str(len(payload)).encode() + b"\r\n\r\n"
        for attempt in (0, 1):
            reader, writer = await self._open()
            try:
                writer.write(head + payload)
                return await self._read(reader)
            except (ConnectionError, asyncio.IncompleteReadError) as error:
                await self.close()
                if attempt:
                    raise WireError(str(error) or type(error).__name__) from error
        raise AssertionError("unreachable")

    async def _read(self, reader: asyncio.StreamReader) -> Answer:
        head = await reader.readuntil(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        parts = lines[0].split(b" ", 2)
        if len(parts) < 2 or not parts[0].startswith(b"HTTP/1."):
            raise WireError(f"not an HTTP response: {lines[0]!r}")
        length, close = None, False
        for line in lines[1:]:
            name, _, value = line.partition(b":")
            name = name.strip().lower()
            if name == b"content-length":
                length = int(value)
            elif name == b"connection" and value.strip().lower() == b"close":
                close = True
        if length is None:
            raise WireError("the answer has no Content-Length")
        body = await reader.readexactly(length) if length else b""
        if close:
            await self.close()
        return Answer(int(parts[1]), body)

    async def close(self) -> None:
        writer, self._reader, self._writer = self._writer, None, None
        if writer is not None:
            writer.close()
            try:
                await writer.wait_closed()
            except (ConnectionError, OSError):
                pass
