"""Kill -9 the server under 32 streaming live trips, twice, on both backends: every point the server
acknowledged is stored exactly once, with what was sent."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import httpx
from sqlalchemy import select

from app.db.tables import LivePoint
from tests.app.api.test_served import free_port
from tests.conftest import REPO

TRIPS = 32
KILLS = 2


def _start(world, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(world.data_dir),
         "--database", world.url, "serve", "--port", str(port)],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        env={**os.environ, "PROCAB_RATE_LIMIT_PER_S": "1e9", "PROCAB_RATE_LIMIT_BURST": "1e9"},
    )  # fmt: skip


def _wait_ready(base: str, server: subprocess.Popen) -> None:
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        assert server.poll() is None, "the server exited"
        try:
            if httpx.get(f"{base}/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError("the server did not come up")


def test_no_acknowledged_point_is_lost_or_duplicated_across_kill_9(world):
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    server = _start(world, port)
    acknowledged: dict[str, dict[int, tuple[float, float, float]]] = {}
    stop = threading.Event()
    lock = threading.Lock()
    try:
        _wait_ready(base, server)
        with httpx.Client(base_url=base, headers=world.headers(), timeout=10) as http:
            trip_ids = [http.post("/v1/trips", json={"user_id": world.user}).json()["trip_id"] for _ in range(TRIPS)]
        points = world.timed_points(world.fresh_trips[0])

        def stream(trip_id: str) -> None:
            """Post point after point; on a dropped connection retry the same point (the client's job)."""
            with httpx.Client(base_url=base, headers=world.headers(), timeout=10) as http:
                seq = 0
                while not stop.is_set():
                    lon, lat, t = points[seq % len(points)]
                    point = (lon + 1e-7 * (seq // len(points)), lat, t + 15.0 * len(points) * (seq // len(points)))
                    body = {"points": [{"seq": seq, "lon": point[0], "lat": point[1], "t": point[2]}]}
                    try:
                        response = http.post(f"/v1/trips/{trip_id}/points", json=body)
                    except httpx.TransportError:
                        time.sleep(0.1)
                        continue  # not acknowledged: send the same point again
                    assert response.status_code == 200, response.text
                    with lock:
                        acknowledged.setdefault(trip_id, {})[seq] = point
                    seq += 1

        threads = [threading.Thread(target=stream, args=(trip_id,), daemon=True) for trip_id in trip_ids]
        for thread in threads:
            thread.start()
        for _ in range(KILLS):
            time.sleep(3.0)
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
            server = _start(world, port)
            _wait_ready(base, server)
        time.sleep(2.0)
        stop.set()
        for thread in threads:
            thread.join(timeout=30)
    finally:
        stop.set()
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
    total = sum(len(points) for points in acknowledged.values())
    assert total > TRIPS * 3, f"only {total} points were acknowledged"
    with world.factory() as session:
        for trip_id, sent in acknowledged.items():
            rows = session.execute(
                select(LivePoint.seq, LivePoint.lon, LivePoint.lat, LivePoint.t).where(LivePoint.trip_id == trip_id)
            ).all()
            stored = {seq: (lon, lat, t) for seq, lon, lat, t in rows}
            assert len(rows) == len(stored)  # once each (the key guarantees it; checked all the same)
            for seq, point in sent.items():
                assert stored.get(seq) == point, (trip_id, seq, point, stored.get(seq))
