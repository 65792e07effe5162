"""Start-up in the background: every served network loaded (on the network pool's loader thread), its default
weights row built, and its first route, path density, prediction and live-trip answer made once in-process, so
that the compiled kernels' first calls, the destination prior and the caches are paid before readiness rather
than by the first callers. ``/healthz`` answers all the while; ``/readyz`` reports this progress.
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.db import queries
from app.db.tables import Network
from app.services.networks import NetworkCapacityError
from app.services.predictor import Predictor, ServedNetwork
from models.matching.trace import Trace

log = logging.getLogger(__name__)

#: the in-process trip of the warm-up (never stored; forgotten after)
WARM_TRIP = "procab-warm-up"
#: fixes of the warm-up's prediction and live trip, and their spacing (s)
WARM_POINTS, WARM_STEP_S = 12, 15.0


@dataclass
class WarmupStatus:
    """Progress of the start-up work, as /readyz and /metrics report it."""

    total: int = 0
    done: int = 0
    current: str | None = None
    finished: bool = False
    skipped: dict[str, str] = field(default_factory=dict)  # over the memory cap: loaded on first use instead
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0


def warm_points(served: ServedNetwork) -> tuple[tuple[float, float], tuple[float, float]]:
    """Two points on roads of ``served``: the segment starts nearest a quarter and three quarters across it."""
    starts = served.network.geometry_lonlat[served.network.geometry_offsets[:-1]]
    west, south, east, north = served.bbox
    out = []
    for f in (0.25, 0.75):
        lon, lat = west + f * (east - west), south + f * (north - south)
        k = int(np.argmin(np.hypot(starts[:, 0] - lon, starts[:, 1] - lat)))
        out.append((float(starts[k, 0]), float(starts[k, 1])))
    return out[0], out[1]


def exercise(predictor: Predictor, session: Session, row: Network) -> None:
    """One of each answer on ``row``'s network, in-process: routes of each profile between two points a quarter
    and three quarters across it, the path density, a prediction and a live trip's first answer along the
    personalised route (nothing is stored)."""
    registry = predictor.registry
    resolved = registry.resolve(session, row, None, need_weights=False)
    served, trained = resolved.network, resolved.weights_or_none is not None
    start, end = warm_points(served)
    origins = served.endpoints("origin", *start)
    destinations = served.endpoints("destination", *end)
    times = registry.times(session, resolved)
    band = times.band(time.time())
    times.moments(band)
    chosen = None
    for profile in ("fastest", "shortest", *(("personalized",) if trained else ())):
        fastest = (times.fastest(band), times.moments(band)[0]) if profile == "fastest" else None
        chosen = predictor.routing.choose_endpoints(resolved, origins, destinations, profile, fastest)
        predictor.routing.routes(resolved, chosen, profile, 2, fastest)
    if not trained or chosen is None:
        return
    origin, goal = chosen.origin.segment, chosen.destination.segment
    if origin != goal:
        predictor.routing.path_density(resolved, origin, goal)
    line = served.network.path_points(chosen.route.segments)
    line = line[np.linspace(0, line.shape[0] - 1, min(WARM_POINTS, line.shape[0])).astype(int)]
    stamps = time.time() - WARM_STEP_S * np.arange(line.shape[0])[::-1]
    trace = Trace(WARM_TRIP, np.column_stack([line, stamps]))
    predictor.destinations.predict(session, resolved, None, trace, 5, times)
    points = [(i, float(lon), float(lat), float(t)) for i, ((lon, lat), t) in enumerate(zip(line, stamps, strict=True))]
    try:
        predictor.live.update(session, resolved, None, WARM_TRIP, points[: max(2, len(points) // 2)], 5)
        predictor.live.update(session, resolved, None, WARM_TRIP, points, 5)
    finally:
        predictor.live.forget([WARM_TRIP])


class Warmup:
    """Runs ``run`` once on a daemon thread: the served networks (the newest version of each name), each
    loaded, warmed (``Registry.warm``) and exercised; ``status`` says how far it is. ``on_done`` runs at the end
    (e.g. ``gc.freeze``)."""

    def __init__(
        self,
        predictor: Predictor,
        factory: sessionmaker[Session],
        *,
        on_done: Callable[[], None] | None = None,
        on_network: Callable[[str, float], None] | None = None,
        also: Callable[[Session, Network], None] | None = None,
    ) -> None:
        self.predictor, self.factory = predictor, factory
        #: a last step for each network (the API's handlers: ``app.api.warm``)
        self.also = also
        self.status = WarmupStatus()
        self._on_done = on_done or (lambda: None)
        self._on_network = on_network or (lambda name, seconds: None)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name="procab-warm-up", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Ask the warm-up to stop after the network it is on (shutdown does not wait for it)."""
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)

    def run(self) -> None:
        started = time.perf_counter()
        try:
            with self.factory() as session:
                names = sorted(set(session.scalars(select(Network.name))))
                rows = [queries.get_network(session, name=name) for name in names]
                session.expunge_all()
            self.status.total = len(rows)
            log.info("warming up %d network(s)", len(rows))
            for row in rows:
                if self._stop.is_set():
                    return
                self._one(row)
        except Exception:  # the database went away at start-up: readiness says so, requests load on demand
            log.exception("warm-up stopped")
            self.status.failed["warm-up"] = "stopped early: see the log"
        finally:
            self.status.current = None
            self.status.seconds = time.perf_counter() - started
            self._on_done()
            self.status.finished = True  # after on_done: what readiness promises is in place
            log.info("warm-up done in %.1f s: %d network(s)", self.status.seconds, self.status.done)

    def _one(self, row: Network) -> None:
        self.status.current = row.name
        began = time.perf_counter()
        registry = self.predictor.registry
        try:
            registry.networks.request(row).result()  # loaded on the pool's thread, waited for here
        except NetworkCapacityError as exc:
            self.status.skipped[row.name] = str(exc)
        except Exception as exc:  # not servable: readiness says so
            log.exception("loading network %s failed", row.name)
            self.status.failed[row.name] = f"{type(exc).__name__}: {exc}"
        else:
            # Warming is an optimisation: a network whose first calls fail here is still served (and its
            # requests answer whatever the failure was), so it only leaves a warning.
            steps = [registry.warm, lambda s, r: exercise(self.predictor, s, r), *([self.also] if self.also else [])]
            for step in steps:
                if self._stop.is_set():  # the server is stopping: its executors are gone
                    break
                try:
                    with self.factory() as session:
                        step(session, row)
                except Exception as exc:
                    log.warning("warming network %s: %s: %s", row.name, type(exc).__name__, exc)
        seconds = time.perf_counter() - began
        self.status.done += 1
        self._on_network(row.name, seconds)
        done, total = self.status.done, self.status.total
        log.info("warm-up: %d/%d network(s) ready (%s in %.2f s)", done, total, row.name, seconds)


def freeze_startup_objects() -> None:
    """What start-up made lives as long as the process: frozen out of the collector's reach (a full collection
    no longer walks it)."""
    gc.freeze()
