"""Live trips streamed point by point at a real server, as a car's client does (a point not acknowledged is sent
again), and the check that every acknowledged point is stored exactly once with what was sent."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import httpx
from sqlalchemy import select

from app.db.tables import LivePoint

Point = tuple[float, float, float]


@dataclass
class PointStreams:
    """``start(trips)`` opens that many live trips for ``user`` and streams ``points`` (lon, lat, t) into each,
    lap after lap (each lap a little east and later, so no two points are alike), until ``finish()``.
    ``on_answer(response, seconds)`` hears of every attempt (``response`` None: the connection failed)."""

    base: str
    headers: dict[str, str]
    user: str
    points: list[Point]
    timeout_s: float = 30.0
    on_answer: Callable[[httpx.Response | None, float], None] | None = None
    acknowledged: dict[str, dict[int, Point]] = field(default_factory=dict)
    stop: threading.Event = field(default_factory=threading.Event)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _threads: list[threading.Thread] = field(default_factory=list)

    def start(self, trips: int) -> None:
        with httpx.Client(base_url=self.base, headers=self.headers, timeout=self.timeout_s) as http:
            trip_ids = [http.post("/v1/trips", json={"user_id": self.user}).json()["trip_id"] for _ in range(trips)]
        self._threads = [threading.Thread(target=self._stream, args=(t,), daemon=True) for t in trip_ids]
        for thread in self._threads:
            thread.start()

    def _point(self, seq: int) -> Point:
        lap, i = divmod(seq, len(self.points))
        lon, lat, t = self.points[i]
        return lon + 1e-7 * lap, lat, t + 15.0 * len(self.points) * lap

    def _stream(self, trip_id: str) -> None:
        with httpx.Client(base_url=self.base, headers=self.headers, timeout=self.timeout_s) as http:
            seq = 0
            while not self.stop.is_set():
                point = self._point(seq)
                body = {"points": [{"seq": seq, "lon": point[0], "lat": point[1], "t": point[2]}]}
                began = time.perf_counter()
                response: httpx.Response | None
                try:
                    response = http.post(f"/v1/trips/{trip_id}/points", json=body)
                except httpx.TransportError:
                    response = None
                if self.on_answer is not None:
                    self.on_answer(response, time.perf_counter() - began)
                if response is not None and response.status_code == 200:
                    with self._lock:
                        self.acknowledged.setdefault(trip_id, {})[seq] = point
                    seq += 1
                else:  # not acknowledged: the same point again, after a moment
                    time.sleep(0.1)

    def finish(self) -> None:
        self.stop.set()
        for thread in self._threads:
            thread.join(timeout=30)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(len(sent) for sent in self.acknowledged.values())

    def assert_all_stored(self, connection: Any) -> None:
        """Every acknowledged point is stored once, as sent (``connection``: a SQLAlchemy connection or session)."""
        for trip_id, sent in self.acknowledged.items():
            rows = connection.execute(
                select(LivePoint.seq, LivePoint.lon, LivePoint.lat, LivePoint.t).where(LivePoint.trip_id == trip_id)
            ).all()
            stored = {seq: (lon, lat, t) for seq, lon, lat, t in rows}
            assert len(rows) == len(stored)  # once each (the key guarantees it; checked all the same)
            for seq, point in sent.items():
                assert stored.get(seq) == point, (trip_id, seq, point, stored.get(seq))
