"""The database going away. PostgreSQL under load: while it is away every request fails fast with a 503
problem+json (never a 500, never a hang), the server recovers by itself within seconds of the database's
return, and every point it acknowledged is stored. The outage is a TCP proxy between procab and the test's
PostgreSQL that drops every connection and refuses new ones, as a restarting server does (restarting the
shared server itself would disturb the other tests; ``PROCAB_OUTAGE_STOP`` and ``PROCAB_OUTAGE_START``, e.g.
``pg_ctlcluster 15 main stop`` / ``start``, run the same test against the real server, by hand). SQLite whose disk
fills up: a 503 that says so, nothing
half-stored, the file intact, and writes again once there is room."""

from __future__ import annotations

import os
import shlex
import socket
import subprocess
import sys
import threading
import time
from collections import Counter

import httpx
import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.engine import make_url

from app.db.tables import LivePoint
from benchmarks.servers import free_port, wait_until_ok
from tests.app.api.conftest import build_world
from tests.conftest import REPO, _fresh_postgres
from tests.reliability.streams import PointStreams

TRIPS = 4
OUTAGE_S = 4.0
#: the longest any request may take, the database away or not
NEVER_HANGS_S = 10.0


def _shut(*sockets: socket.socket) -> None:
    """Shut both directions of each socket, ignoring one already closed."""
    for s in sockets:
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


class Proxy:
    """A TCP proxy to ``target``; ``cut()`` drops every connection and refuses new ones until ``restore()``."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.up = True
        self._pairs: list[tuple[socket.socket, socket.socket]] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            if not self.up:
                client.close()  # a server that is restarting: the connection ends at once
                continue
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._pairs.append((client, upstream))
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    @staticmethod
    def _pipe(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            _shut(source, sink)

    def cut(self) -> None:
        self.up = False
        with self._lock:
            pairs, self._pairs = self._pairs, []
        for pair in pairs:
            _shut(*pair)

    def restore(self) -> None:
        self.up = True


@pytest.fixture(scope="module")
def proxied_world(tmp_path_factory):
    base = os.environ.get("PROCAB_TEST_PG_URL")
    if not base:
        pytest.skip("the database outage runs on PostgreSQL: PROCAB_TEST_PG_URL")
    direct, drop = _fresh_postgres(base)
    parsed = make_url(direct)
    proxy = Proxy((parsed.host or "127.0.0.1", parsed.port or 5432))
    through = parsed.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False)
    try:
        yield build_world(through, tmp_path_factory.mktemp("outage")), proxy, direct
    finally:
        drop()


def test_requests_fail_fast_with_503_while_the_database_is_away_and_recover_with_every_acked_point(proxied_world):
    world, proxy, direct = proxied_world
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(world.data_dir),
         "--database", world.url, "serve", "--port", str(port)],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        env={**os.environ, "PROCAB_RATE_LIMIT_PER_S": "1e9", "PROCAB_RATE_LIMIT_BURST": "1e9"},
    )  # fmt: skip
    statuses: Counter[tuple[int, str]] = Counter()
    slowest = [0.0]
    successes: list[float] = []  # monotonic times of 2xx answers
    lock = threading.Lock()

    def record(response: httpx.Response | None, took: float) -> None:
        status = 0 if response is None else response.status_code  # 0: the connection failed
        code = response.json().get("code", "") if response is not None and status >= 400 else ""
        with lock:
            statuses[(status, code)] += 1
            slowest[0] = max(slowest[0], took)
            if 200 <= status < 300:
                successes.append(time.monotonic())

    points = world.timed_points(world.fresh_trips[0])
    streams = PointStreams(base, world.headers(), world.user, points, on_answer=record)
    stop = streams.stop

    try:
        wait_until_ok(f"{base}/readyz", server, 120, poll_s=0.2)
        streams.start(TRIPS)

        def routes() -> None:
            segments = world.fresh_trips[1]
            line = world.timed_points(segments)
            params = {"origin": f"{line[0][0]},{line[0][1]}", "destination": f"{line[-1][0]},{line[-1][1]}",
                      "user_id": world.user}  # fmt: skip
            with httpx.Client(base_url=base, headers=world.headers(), timeout=30) as http:
                while not stop.is_set():
                    began = time.perf_counter()
                    record(http.get("/v1/routes", params=params), time.perf_counter() - began)
                    time.sleep(0.05)

        threads = [threading.Thread(target=routes, daemon=True)]
        for thread in threads:
            thread.start()
        time.sleep(2.0)
        stop_server, start_server = os.environ.get("PROCAB_OUTAGE_STOP"), os.environ.get("PROCAB_OUTAGE_START")
        if stop_server and start_server:  # the real server stopped and started (by hand: it is shared)
            subprocess.run(shlex.split(stop_server), check=True)
        else:
            proxy.cut()
        time.sleep(OUTAGE_S)
        with lock:
            during = dict(statuses)
        if stop_server and start_server:
            subprocess.run(shlex.split(start_server), check=True)
        else:
            proxy.restore()
        back = time.monotonic()
        while time.monotonic() - back < 15.0:
            with lock:
                if successes and successes[-1] > back:
                    break
            time.sleep(0.05)
        with lock:
            recovered = next((t for t in successes if t > back), None)
        time.sleep(2.0)
        streams.finish()
        for thread in threads:
            thread.join(timeout=30)
    finally:
        streams.finish()
        proxy.restore()
        server.terminate()
        server.wait(timeout=30)

    unavailable = during.get((503, "DatabaseUnavailable"), 0)
    assert unavailable > 0, during  # the outage was seen
    assert set(statuses) <= {(200, ""), (503, "DatabaseUnavailable")}, statuses  # never a 500, nothing else
    assert slowest[0] < NEVER_HANGS_S, f"a request took {slowest[0]:.1f} s"
    assert recovered is not None and recovered - back <= 10.0, "the server did not recover within 10 s"
    engine = create_engine(direct)
    try:
        with engine.connect() as connection:
            streams.assert_all_stored(connection)
    finally:
        engine.dispose()
    assert streams.total > TRIPS * 5


def test_a_full_disk_on_sqlite_is_a_503_that_says_so_and_the_database_stays_intact(tmp_path):
    """SQLite's limit on the file's pages (``PRAGMA max_page_count``) fails a write exactly as a full disk
    does (SQLITE_FULL, "database or disk is full")."""
    from fastapi.testclient import TestClient
    from sqlalchemy import event, text

    from app.api import create_app

    world = build_world(f"sqlite:///{tmp_path / 'procab.db'}", tmp_path)
    app = create_app(world.settings(preload_networks=False))
    engine = app.state.procab.factory.kw["bind"]
    room = {"pages": 0}

    @event.listens_for(engine, "connect")
    def cap(connection, _record):  # every new connection: at most this many pages (0: no cap)
        if room["pages"]:
            connection.execute(f"PRAGMA max_page_count = {room['pages']}")

    points = world.timed_points(world.fresh_trips[0])
    with TestClient(app) as client:
        trip = world.start_trip(client)
        with engine.connect() as connection:
            room["pages"] = connection.execute(text("PRAGMA page_count")).scalar() + 1
        engine.dispose()  # the pooled connections go; new ones carry the cap
        acked, full = {}, None
        for seq in range(2000):
            lon, lat, t = points[seq % len(points)]
            t += 15.0 * len(points) * (seq // len(points))
            body = {"points": [{"seq": seq, "lon": lon, "lat": lat, "t": t}]}
            response = client.post(f"/v1/trips/{trip}/points", json=body, headers=world.headers())
            if response.status_code != 200:
                full = response
                break
            acked[seq] = (lon, lat, t)
        assert full is not None, "the capped file never filled"
        assert full.status_code == 503, full.text
        problem = full.json()
        assert problem["code"] == "DatabaseUnavailable" and "disk is full" in problem["detail"], problem
        assert full.headers["Retry-After"]
        room["pages"] = 0
        engine.dispose()  # room again: the next write goes through
        seq = len(acked)
        lon, lat, t = points[seq % len(points)]
        t += 15.0 * len(points) * (seq // len(points))
        again = client.post(f"/v1/trips/{trip}/points", json={"points": [{"seq": seq, "lon": lon, "lat": lat, "t": t}]},
                            headers=world.headers())  # fmt: skip
        assert again.status_code == 200, again.text
    with engine.connect() as connection:
        assert connection.execute(text("PRAGMA integrity_check")).scalar() == "ok"
        rows = connection.execute(
            select(LivePoint.seq, LivePoint.lon, LivePoint.lat, LivePoint.t).where(LivePoint.trip_id == trip)
        ).all()
    stored = {seq: (lon, lat, t) for seq, lon, lat, t in rows}
    assert all(stored.get(seq) == point for seq, point in acked.items())
    assert set(stored) == set(acked) | {len(acked)}, "nothing of the refused write was stored"
