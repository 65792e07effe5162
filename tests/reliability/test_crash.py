"""Kill -9 the server under 32 streaming live trips, twice, on both backends: every point the server
acknowledged is stored exactly once, with what was sent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx

from benchmarks.servers import free_port, wait_until_ok
from tests.conftest import REPO
from tests.reliability.streams import PointStreams

TRIPS = 32
KILLS = 2


def _start(world, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(world.data_dir),
         "--database", world.url, "serve", "--port", str(port)],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        env={**os.environ, "PROCAB_RATE_LIMIT_PER_S": "1e9", "PROCAB_RATE_LIMIT_BURST": "1e9"},
    )  # fmt: skip


def test_no_acknowledged_point_is_lost_or_duplicated_across_kill_9(world):
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    server = _start(world, port)
    refused: list[int] = []  # a dropped connection (0) or a restarting server's 503 is retried: the client's job

    def answered(response: httpx.Response | None, _seconds: float) -> None:
        if response is not None and response.status_code not in (200, 503):
            refused.append(response.status_code)

    points = world.timed_points(world.fresh_trips[0])
    streams = PointStreams(base, world.headers(), world.user, points, timeout_s=10, on_answer=answered)
    try:
        wait_until_ok(f"{base}/healthz", server, 90, poll_s=0.2)
        streams.start(TRIPS)
        for _ in range(KILLS):
            time.sleep(3.0)
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
            server = _start(world, port)
            wait_until_ok(f"{base}/healthz", server, 90, poll_s=0.2)
        time.sleep(2.0)
        streams.finish()
    finally:
        streams.finish()
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
    assert not refused, refused
    total = streams.total
    assert total > TRIPS * 3, f"only {total} points were acknowledged"
    with world.factory() as session:
        streams.assert_all_stored(session)
