"""Live trips: each trip's online matcher and destination posterior, advanced point by point, and the
typed ``LiveUpdate`` a points request answers with.

Per live trip (bounded by count and bytes; a miss rebuilds from the stored points, so any worker can serve any
trip): its online matcher's Viterbi state and its destination tracker (Z(o→·) once per trip, one Z(x→·) per
new segment), and the last answer, kept while the car stays on one segment.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from app.db import queries
from app.db.tables import Network
from app.io.traces import TRIP
from app.matching import trips_to_store
from app.services.cache import LRU, Observers
from app.services.destinations import ETA_PLACES, Destinations, EndingChance, NextTurns
from app.services.registry import Registry, Resolved, ServedNetwork
from app.services.times import Duration, ServedTimes
from models.errors import ProcabError
from models.matching.hmm import Break, OnlineMatcher
from models.matching.trace import Trace
from models.maxent.destinations import DestinationTracker, Place
from models.network.planning import Route, RoutePlanner
from models.timing.durations import Pace

#: a live trip's point: (seq, lon, lat, t)
LivePoint = tuple[int, float, float, float]


class PointsOutOfOrderError(ProcabError):
    """A point's time is earlier than the time of a point before it (by seq)."""

    field = "points"


def merge_points(stored: Sequence[LivePoint], incoming: Sequence[LivePoint]) -> list[LivePoint]:
    """A trip's points after a request: the stored ones and the new ones (a repeated seq keeps the stored
    point, or the request's first), by seq. Times must not decrease with seq: ``PointsOutOfOrderError`` names
    the first point that goes back."""
    last = stored[-1][0] if stored else -1
    if all(point[0] > last for point in incoming):  # a car's usual request: only points after the stored ones
        fresh: dict[int, LivePoint] = {}
        for point in incoming:
            fresh.setdefault(point[0], point)
        ordered = [*stored[-1:], *(fresh[seq] for seq in sorted(fresh))]  # only these can be out of time order
        _check_times(ordered)
        return [*stored, *ordered[1 if stored else 0 :]]
    merged = {point[0]: point for point in stored}
    for point in incoming:
        merged.setdefault(point[0], point)
    ordered = [merged[seq] for seq in sorted(merged)]
    _check_times(ordered)
    return ordered


def _check_times(points: Sequence[LivePoint]) -> None:
    for before, after in pairwise(points):
        if after[3] < before[3]:
            raise PointsOutOfOrderError(
                f"points: point seq {after[0]} (t={after[3]:g}) is earlier than seq {before[0]}"
            )


#: seconds without an update after which a live trip's state leaves this process's cache
IDLE_S = 300.0
#: how often the cache is swept for idle trips
SWEEP_EVERY_S = 30.0


@dataclass
class LiveState:
    """A live trip's cached state: the stored points it has seen (seq, lon, lat, t; by seq), its matcher and
    tracker."""

    weights_id: int
    points: list[LivePoint]
    matcher: OnlineMatcher
    tracker: DestinationTracker | None = None
    incidents: tuple[int, ...] = ()
    answer: LiveAnswer | None = None  # the last update's places, guess and route sums (``LiveAnswer.serves``)
    touched: float = field(default_factory=time.monotonic)  # its last update here (``LiveTrips.idle_s``)

    @property
    def points_seen(self) -> int:
        return len(self.points)

    @property
    def nbytes(self) -> int:
        """What the trip holds that grows with the network: its tracker's vectors (its points and Viterbi
        state are small beside them)."""
        return 0 if self.tracker is None else self.tracker.nbytes


@dataclass(frozen=True)
class LiveAnswer:
    """What a live update computed from where the car is — the posterior's places and best guess, the route
    sums to the places and the remaining route — kept with what it was computed from. A car stays on one
    segment over several updates (stopped at a light, or slow in traffic): the
    same tracker (origin, weights, incidents) and the same current segment give the same posterior, and the
    same band the same sums; only the pace, from the elapsed time, is new (``ServedTimes.at_pace``)."""

    tracker: DestinationTracker
    current: int
    k: int
    times: ServedTimes
    band: int | None
    planner: RoutePlanner
    places: list[Place]
    best_guess: tuple[float, float]
    ending_soon: EndingChance | None
    next_turns: NextTurns | None
    driven_m: float
    goals: list[int]
    sums: NDArray[np.float64]
    route: Route | None

    def serves(
        self,
        tracker: DestinationTracker,
        current: int,
        k: int,
        times: ServedTimes,
        band: int | None,
        planner: RoutePlanner,
        driven_m: float,
    ) -> bool:
        return (
            self.tracker is tracker
            and self.current == current
            and self.driven_m == driven_m
            and self.k == k
            and self.times is times
            and self.band == band
            and self.planner is planner
        )


@dataclass(frozen=True)
class LiveUpdate:
    """What a live trip's points say now: where the car is matched (``current_segment``, None before any point
    matches), the matched ``path`` and where it broke, the top places with their remaining times (``etas``, by
    place segment), the best single guess and the remaining route to the most likely place."""

    current_segment: int | None = None
    path: list[int] = field(default_factory=list)
    breaks: list[Break] = field(default_factory=list)
    destinations: list[Place] = field(default_factory=list)
    best_guess: tuple[float, float] | None = None
    ending_soon: EndingChance | None = None
    next_turns: NextTurns | None = None
    route: Route | None = None
    etas: dict[int, Duration] = field(default_factory=dict)


class LiveTrips:
    """The live trips one process has seen. Thread-safe; ``lock`` serialises the updates of one trip."""

    def __init__(
        self,
        registry: Registry,
        destinations: Destinations,
        observers: Observers | None = None,
        *,
        capacity: int = 4096,
        memory_mb: float = 1024.0,
        idle_s: float = IDLE_S,
    ) -> None:
        observers = observers or Observers()
        self.registry, self.destinations = registry, destinations
        #: a trip not updated here for this long leaves the cache: one that ended in another process, or went
        #: quiet (its points are stored: it is rebuilt from them if it sends again)
        self.idle_s = idle_s
        self._swept = time.monotonic()
        self._live: LRU[str, LiveState] = LRU(
            capacity,
            "live_trip",
            observers.cache_lookup,
            weigh=lambda state: state.nbytes,
            max_bytes=int(memory_mb * 2**20),
        )
        self._locks: LRU[str, threading.Lock] = LRU(capacity, "live_lock")
        self._on_solve = observers.solve

    @contextmanager
    def lock(self, trip_id: str) -> Iterator[None]:
        """Serialises updates of one live trip inside this process."""
        lock = self._locks.get_or_create(trip_id, threading.Lock)
        with lock:
            yield

    def update(
        self,
        session: Session,
        resolved: Resolved,
        user: str | None,
        trip_id: str,
        points: Sequence[LivePoint],
        k: int,
    ) -> LiveUpdate:
        """Advance a live trip to all its stored ``points`` (seq, lon, lat, t), sorted by seq: only the new
        ones are matched when the cache holds the trip, otherwise it is rebuilt from all of them."""
        state, current, path = self._matched(resolved, trip_id, points)
        if current is None:
            return LiveUpdate(breaks=state.matcher.break_points)
        served, weights = resolved.network, resolved.weights
        origin = int(path[0]) if path.shape[0] else current
        # The posterior is a function of the points alone: the trip's origin is where its path starts now
        # (more points can move the matched start), so that any server, whichever points it saw, answers alike.
        if state.tracker is None or state.tracker.origin != origin:
            state.tracker = self.destinations.tracker(session, resolved, user, origin)
            state.tracker.probability(current)  # its vectors, all of them, before it is weighed
            state.tracker.prepare_turns()
            self._live.put(trip_id, state)  # weighed again: the cache's bytes count the new tracker
        tracker, planner = state.tracker, weights.planner
        times = self.registry.times(session, resolved)
        last_t = float(points[-1][3])
        band = times.band(last_t if last_t == last_t else time.time())
        kept = state.answer
        driven = float(served.network.length_m[path].sum()) if path.shape[0] else 0.0
        if kept is None or not kept.serves(tracker, current, k, times, band, planner, driven):
            found = self.destinations.answer(
                served, tracker, current, k, ending=resolved.ending, driven_m=driven, turn_cost=planner.turn_cost
            )
            started = time.perf_counter()
            # The remaining route (to the most likely place) comes from the ETAs' own search.
            goals = [p.segment for p in found.places[:ETA_PLACES]]
            goal = found.places[0].segment if found.places and found.places[0].segment != current else None
            sums, route = (
                times.remaining_sums(planner, current, goals, band, route_to=goal)
                if goals
                else (np.empty((0, 2)), None)
            )
            self._on_solve("eta", time.perf_counter() - started)
            kept = state.answer = LiveAnswer(
                tracker, current, k, times, band, planner, found.places, found.best_guess, found.ending_soon,
                found.next_turns, driven, goals, sums, route,
            )  # fmt: skip
        pace = self._pace(times, state, points, current, path, band)
        return LiveUpdate(
            current_segment=current,
            path=[int(s) for s in path],
            breaks=state.matcher.break_points,
            destinations=kept.places,
            best_guess=kept.best_guess,
            ending_soon=kept.ending_soon,
            next_turns=kept.next_turns,
            route=kept.route,
            etas=times.at_pace(current, kept.goals, band, pace, kept.sums),
        )

    def _matched(
        self, resolved: Resolved, trip_id: str, points: Sequence[LivePoint]
    ) -> tuple[LiveState, int | None, NDArray[np.int64]]:
        """The trip's state with every point matched, its current segment and its path so far."""
        served, weights = resolved.network, resolved.weights
        now = time.monotonic()
        self._sweep(now)
        state = self._live.get(trip_id)
        with served.matcher() as matcher:
            seen = 0 if state is None else state.points_seen
            # Points are unique by seq, sorted, and only ever added: the first ``seen`` are the ones matched
            # exactly when the last of them is (a point that arrived out of order shifts it: matched again).
            if (
                state is None
                or state.weights_id != weights.weights_id
                or seen > len(points)
                or (seen > 0 and points[seen - 1] != state.points[-1])
            ):
                state = LiveState(weights.weights_id, [], OnlineMatcher(matcher), incidents=weights.incidents)
                self._live.put(trip_id, state)
            elif state.incidents != weights.incidents:  # an incident began or ended: new costs, same points
                state.tracker, state.incidents = None, weights.incidents
            # The trip's Viterbi state is its own; the search workspaces are borrowed for this update.
            started = time.perf_counter()
            state.matcher.matcher = matcher
            new = points[state.points_seen :]
            for _seq, lon, lat, t in new:
                state.matcher.push(lon, lat, t)
            state.points.extend(new)
            current = state.matcher.current_segment
            path = state.matcher.path_so_far()
            self._on_solve("match", time.perf_counter() - started)
        state.touched = now
        return state, current, path

    @staticmethod
    def _pace(
        times: ServedTimes,
        state: LiveState,
        points: Sequence[LivePoint],
        current: int,
        path: NDArray[np.int64],
        band: int | None,
    ) -> Pace:
        """The trip's pace so far, in the band of the last point: its current piece (since the last break)."""
        breaks = state.matcher.break_points
        first = breaks[-1].before if breaks else 0
        elapsed = float(points[-1][3]) - float(points[min(first, len(points) - 1)][3])
        return times.piece_pace(elapsed, path, current, band)

    def points(self, session: Session, trip_id: str, stored: int) -> list[LivePoint]:
        """A live trip's ``stored`` points (seq, lon, lat, t; by seq): from this process's cache when it has
        seen as many (points are only ever added, so the same count is the same points: the count comes with
        the trip's row instead of reading them all), else read (another process added some, or the trip is
        not cached)."""
        state = self._live.get(trip_id)
        if state is not None and stored == state.points_seen:
            return list(state.points)
        return queries.live_points(session, trip_id=trip_id)

    def end(
        self, session: Session, served: ServedNetwork, network: Network, trip: queries.FoundTrip, *, keep: bool
    ) -> int | None:
        """End a live trip in the caller's transaction: with ``keep``, its points map-matched as a whole and stored
        as a trip for training (when they match two segments or more; the pieces of a trace that broke as
        pieces, ``app.matching.trips_to_store``). Returns the stored trip's id."""
        points = queries.live_points(session, trip_id=trip.id)
        stored_id = trip.stored_trip_id
        if keep and len(points) >= 2:
            lonlat_t = np.asarray([[lon, lat, t] for _, lon, lat, t in points], dtype=np.float64)
            trace = Trace(trip.id, lonlat_t, trip.user)
            with served.matcher() as matcher:
                matched = matcher.match(trace)
            if matched.segments.shape[0] >= 2:
                external_id = f"live-{trip.id}"
                kept = trips_to_store(trace, matched, user=trip.user, external_id=external_id, source="live", kind=TRIP)
                queries.add_trips(session, network=network, trips=kept)
                stored_id = queries.trip_id_of(session, network_id=network.id, user=trip.user, external_id=external_id)
        queries.end_live_trip(session, trip_id=trip.id, stored_trip_id=stored_id)
        self.forget([trip.id])
        return stored_id

    def _sweep(self, now: float) -> None:
        """Drop the trips idle for ``idle_s`` (at most every ``SWEEP_EVERY_S``)."""
        if now - self._swept < SWEEP_EVERY_S:
            return
        self._swept = now
        self._live.pop_where(lambda state: now - state.touched > self.idle_s)

    def forget(self, trip_ids: Sequence[str]) -> None:
        """Drop what this process cached of these trips (ended, or their user deleted)."""
        for trip_id in trip_ids:
            self._live.pop(trip_id)

    def cache_sizes(self) -> dict[str, tuple[int, int]]:
        """(entries, bytes) of the live trips' state."""
        return {"live_trip": (len(self._live), self._live.nbytes)}
