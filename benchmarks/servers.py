"""Real ``procab serve`` processes for benchmarks and the tests that run servers: a free port, and waiting for an
address to answer 200 while the process lives."""

from __future__ import annotations

import socket
import subprocess
import time
import urllib.error
import urllib.request


class NotReady(RuntimeError):
    """The server exited, or did not answer 200 in time; the message says which (and what it printed when its
    stderr is a pipe)."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until_ok(url: str, process: subprocess.Popen, deadline_s: float, poll_s: float = 0.1) -> float:
    """Seconds until ``GET url`` answers 200; ``NotReady`` when ``process`` exits first or ``deadline_s`` passes."""
    started = time.perf_counter()
    while True:
        if process.poll() is not None:
            said = process.stderr.read() if process.stderr is not None else ""
            said = said.decode(errors="replace") if isinstance(said, bytes) else said
            raise NotReady(f"the server exited with {process.returncode} before {url} answered: {said[-2000:]}")
        try:
            with urllib.request.urlopen(url, timeout=5) as answer:
                if answer.status == 200:
                    return time.perf_counter() - started
        except (urllib.error.URLError, OSError):
            pass
        if time.perf_counter() - started > deadline_s:
            raise NotReady(f"{url} did not answer 200 in {deadline_s:.0f} s")
        time.sleep(poll_s)
