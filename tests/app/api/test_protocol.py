"""A request's head has a deadline (app.api.protocol): trickling or silent clients get a 408 and
lose their connection; well-behaved ones, kept alive between requests, do not notice."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from collections.abc import Iterator

import pytest
import uvicorn

from app.api import protocol
from benchmarks.servers import free_port

DEADLINE_S = 0.5


async def _hello(scope, receive, send) -> None:  # the smallest ASGI app: the protocol is what is tested
    if scope["type"] != "http":
        return
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-length", b"2")]})
    await send({"type": "http.response.body", "body": b"ok"})


@pytest.fixture
def server(monkeypatch) -> Iterator[int]:
    monkeypatch.setattr(protocol, "header_timeout_s", lambda: DEADLINE_S)
    port = free_port()
    config = uvicorn.Config(
        _hello, host="127.0.0.1", port=port, http=protocol.HeaderDeadlineProtocol, log_level="error", lifespan="off"
    )
    running = uvicorn.Server(config)
    thread = threading.Thread(target=running.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not running.started and time.monotonic() < deadline:
        time.sleep(0.02)
    assert running.started
    yield port
    running.should_exit = True
    thread.join(10)


def _read_all(connection: socket.socket) -> bytes:
    received = b""
    while chunk := connection.recv(4096):
        received += chunk
    return received


def _request(connection: socket.socket) -> bytes:
    connection.sendall(b"GET / HTTP/1.1\r\nhost: x\r\n\r\n")
    received = b""
    while not received.endswith(b"ok"):
        chunk = connection.recv(4096)
        assert chunk, "closed before the response"
        received += chunk
    return received


def test_a_trickled_head_is_a_408_and_the_connection_closes_at_the_deadline(server):
    started = time.monotonic()
    with socket.create_connection(("127.0.0.1", server), timeout=5) as connection:
        try:
            for byte in b"GET / HTTP/1.1\r\nhost: x\r\nx-slow: yes\r\n":
                connection.send(bytes([byte]))  # one byte every 50 ms: ~2 s for the head
                time.sleep(0.05)
        except (BrokenPipeError, ConnectionResetError):
            pass
        received = _read_all(connection)
    assert received.startswith(b"HTTP/1.1 408 Request Timeout")
    assert b"application/problem+json" in received and b"RequestTimeout" in received
    assert time.monotonic() - started < DEADLINE_S + 1.5


def test_silent_connections_are_closed_too_many_at_once(server):
    connections = [socket.create_connection(("127.0.0.1", server), timeout=5) for _ in range(50)]
    started = time.monotonic()
    try:
        answers = [_read_all(c) for c in connections]
    finally:
        for c in connections:
            c.close()
    assert all(a.startswith(b"HTTP/1.1 408") for a in answers)
    assert time.monotonic() - started < DEADLINE_S + 2.0
    with socket.create_connection(("127.0.0.1", server), timeout=5) as connection:
        assert _request(connection).startswith(b"HTTP/1.1 200")  # the server still answers at once


def test_a_kept_alive_connection_gets_a_new_deadline_for_each_request(server):
    with socket.create_connection(("127.0.0.1", server), timeout=5) as connection:
        assert _request(connection).startswith(b"HTTP/1.1 200")
        time.sleep(2 * DEADLINE_S)  # idle longer than the head's deadline, shorter than keep-alive (5 s)
        assert _request(connection).startswith(b"HTTP/1.1 200")


class _RecordingTransport:
    def __init__(self) -> None:
        self.writes: list[bytes] = []
        self.closed = self.aborted = False

    def write(self, data: bytes) -> None:
        self.writes.append(bytes(data))

    def is_closing(self) -> bool:
        return self.closed or self.aborted

    def close(self) -> None:
        self.closed = True

    def abort(self) -> None:
        self.aborted = True

    def get_extra_info(self, name: str) -> str:
        return f"info:{name}"


def test_an_answers_head_and_body_leave_in_one_write():
    """Uvicorn writes a head and then a body; within one turn of the loop they reach the socket as one write
    (the reader wakes once), a large answer goes at once, close sends what is pending, abort drops it."""
    loop = asyncio.new_event_loop()
    try:
        real = _RecordingTransport()
        transport = protocol.CoalescingTransport(real, loop)  # type: ignore[arg-type]
        transport.write(b"HTTP/1.1 200 OK\r\n\r\n")
        transport.write(memoryview(b"ok"))
        assert real.writes == []
        loop.run_until_complete(asyncio.sleep(0))
        assert real.writes == [b"HTTP/1.1 200 OK\r\n\r\nok"]
        loop.run_until_complete(asyncio.sleep(0))
        assert len(real.writes) == 1  # nothing pending, nothing written
        big = b"x" * (protocol.COALESCE_MAX_BYTES + 1)
        transport.write(b"head")
        transport.write(big)
        assert real.writes[-1] == b"head" + big  # past the bound: at once
        transport.write(b"last")
        transport.close()
        assert real.writes[-1] == b"last" and real.closed
        loop.run_until_complete(asyncio.sleep(0))  # the scheduled flush finds nothing
        assert real.writes[-1] == b"last"
        assert transport.get_extra_info("peername") == "info:peername"  # the rest is the transport's
        dropped = _RecordingTransport()
        other = protocol.CoalescingTransport(dropped, loop)  # type: ignore[arg-type]
        other.write(b"never")
        other.abort()
        loop.run_until_complete(asyncio.sleep(0))
        assert dropped.writes == [] and dropped.aborted
    finally:
        loop.close()


def test_the_served_protocol_writes_through_the_coalescing_transport(server, monkeypatch):
    flushed: list[list[bytes]] = []
    original = protocol.CoalescingTransport.flush

    def recording(self: protocol.CoalescingTransport) -> None:
        if self._pending:
            flushed.append(list(self._pending))
        original(self)

    monkeypatch.setattr(protocol.CoalescingTransport, "flush", recording)
    with socket.create_connection(("127.0.0.1", server), timeout=5) as connection:
        answer = _request(connection)
    assert answer.startswith(b"HTTP/1.1 200") and answer.endswith(b"\r\n\r\nok")
    assert [len(parts) for parts in flushed] == [2]  # the head and the body, in one write
    assert flushed[0][0].startswith(b"HTTP/1.1 200") and flushed[0][1] == b"ok"
