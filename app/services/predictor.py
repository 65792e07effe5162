"""The serving facade: one per API process, holding the services by job, each with its own caches.

- ``registry`` (``app.services.registry``): served networks, weights rows (solver state, planners, landmarks),
  travel times, incidents, and what resolves a request to them;
- ``routing``: routes, their probabilities, path densities;
- ``destinations``: the destination prior and the posterior's answer, shared by predictions and live trips;
- ``live``: live trips' matchers and trackers, answering with a ``LiveUpdate``.
Every cache is in-process and bounded; a miss recomputes, so any API worker can answer any request.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from app.services.cache import LRU, CacheLimits, Observers
from app.services.destinations import Destinations
from app.services.live_trips import LiveTrips, LiveUpdate
from app.services.registry import NoSegmentError, Registry, Resolved, ServedNetwork, ServedWeights
from app.services.routing import Routing

__all__ = [
    "LRU",
    "CacheLimits",
    "LiveUpdate",
    "NoSegmentError",
    "Observers",
    "Predictor",
    "Registry",
    "Resolved",
    "ServedNetwork",
    "ServedWeights",
]  # fmt: skip


class Predictor:
    """The services one API process serves with. Thread-safe: FastAPI runs the sync handlers on a thread pool."""

    def __init__(self, data_dir: Path, limits: CacheLimits | None = None, observers: Observers | None = None) -> None:
        limits, observers = limits or CacheLimits(), observers or Observers()
        self.registry = Registry(data_dir, limits, observers)
        self.routing = Routing(self.registry, observers)
        self.destinations = Destinations(observers)
        self.live = LiveTrips(
            self.registry, self.destinations, observers, capacity=limits.trips_capacity, memory_mb=limits.live_memory_mb
        )

    def forget_user(self, weights_ids: Sequence[int], live_trip_ids: Sequence[str]) -> None:
        """Drop what this process cached of a deleted user: their weights rows and live trips (the trip-end
        priors need nothing: the deletion moved their key)."""
        self.registry.forget_weights(weights_ids)
        self.live.forget(live_trip_ids)

    def shutdown(self) -> None:
        """Stop background work: queued network loads and factorisations are dropped (a process that is
        stopping does not wait for them)."""
        self.registry.shutdown()

    def cache_sizes(self) -> dict[str, tuple[int, int]]:
        """(entries, bytes) of the caches that hold solver state (bytes only where they are weighed)."""
        return {**self.registry.cache_sizes(), **self.live.cache_sizes()}
