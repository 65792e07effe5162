"""Where a trip is going: the one destination prior the server answers with (``models.maxent.destinations.
PopulationPrior`` over the stored whole trips, under the training's ``PriorChoice``) and the one answer of a
posterior — its top places and best single guess — that predictions and live trips share."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from app.db import queries
from app.services.cache import LRU, Observers
from app.services.registry import Resolved, ServedNetwork
from app.services.times import Duration, ServedTimes
from models.matching.hmm import MatchResult
from models.matching.trace import Trace
from models.maxent.destinations import (
    DestinationTracker,
    Place,
    PopulationPrior,
    PriorChoice,
    SegmentIndex,
    places,
    point_estimate,
)
from models.maxent.progress import EndingSoon, pulled_guess
from models.timing.incidents import IncidentEffect

#: predictions and live trips give remaining times to this many of their top places (one route search each)
ETA_PLACES = 5
#: a cache key of stored trip ends: (network, user id or −1 for everyone, newest trip id, trip removals)
EndsKey = tuple[int, int, int, int]


@dataclass(frozen=True)
class _HeldEnds:
    """Cached trip ends: how many whole trips they were read of (empty paths too) and their (n, 2) ends."""

    stored: int
    ends: NDArray[np.int64]


@dataclass(frozen=True)
class EndingChance:
    """The chance that the trip ends within ``within_m`` more metres of driving (``EndingSoon``)."""

    within_m: float
    probability: float


def best_guess(
    index: SegmentIndex,
    probability: NDArray[np.float64],
    current: int | None = None,
    ending: EndingSoon | None = None,
    driven_m: float = 0.0,
) -> tuple[tuple[float, float], EndingChance | None]:
    """(lon, lat) of the posterior's geometric median (``point_estimate``), rounded to 6 decimals; with the
    training's ``ending`` and the car on segment ``current`` after ``driven_m`` metres, pulled toward the car by
    the chance the trip ends within the stretch (``pulled_guess``), and that chance."""
    guess = point_estimate(index.xy, probability, cells=index.cells)
    chance = None
    if ending is not None and current is not None:
        q = float(ending.probability(driven_m))
        guess = pulled_guess(index.xy[current], guess, q)
        chance = EndingChance(ending.stretch_m, round(q, 4))
    lon, lat = index.to_lonlat(guess[None, :])[0]
    return (round(float(lon), 6), round(float(lat), 6)), chance


@dataclass(frozen=True)
class NextTurn:
    """One way on from the car's segment: the segment it leads to, its midpoint (lon, lat) and P(it is next)."""

    segment: int
    lon: float
    lat: float
    probability: float


@dataclass(frozen=True)
class NextTurns:
    """The next turn's distribution at the car's segment, marginal over the destination posterior, most likely
    first, and the chance that the trip ends on this segment instead."""

    turns: list[NextTurn]
    ends_here: float


def next_turns(
    served: ServedNetwork, tracker: DestinationTracker, current: int, turn_cost: NDArray[np.float64]
) -> NextTurns:
    """``DestinationTracker.next_turns`` at segment ``current`` with the served planner's turn costs (−θ·f)."""
    network = served.network
    start, end = int(network.turn_offsets[current]), int(network.turn_offsets[current + 1])
    targets = network.turn_targets[start:end].astype(np.int64)
    chance, stop = tracker.next_turns(current, targets, -turn_cost[start:end])
    lonlat = served.segments.lonlat
    turns = [
        NextTurn(int(t), round(float(lonlat[t, 0]), 6), round(float(lonlat[t, 1]), 6), round(float(p), 4))
        for t, p in zip(targets, chance, strict=True)
    ]
    return NextTurns(sorted(turns, key=lambda turn: -turn.probability), round(stop, 4))


@dataclass(frozen=True)
class DestinationAnswer:
    """What a posterior answers: its top places, its best single guess (lon, lat), the chance the trip ends
    soon that pulled it toward the car (None without a trained ``EndingSoon``) and the next turn."""

    places: list[Place]
    best_guess: tuple[float, float]
    ending_soon: EndingChance | None = None
    next_turns: NextTurns | None = None
    #: remaining time to the top places, by place segment (predictions; live trips keep their own)
    etas: dict[int, Duration] = field(default_factory=dict)


class Destinations:
    """The destination prior (cached per network, user and stored trips) and the posterior's answer."""

    def __init__(self, observers: Observers | None = None) -> None:
        observers = observers or Observers()
        on_cache_lookup = observers.cache_lookup
        # Each cache holds one version per network and user (and prior choice): a newer trip replaces what the
        # older ones made, so superseded entries do not pile up to the caps as trips keep arriving.
        self._ends: LRU[tuple[int, int], tuple[EndsKey, _HeldEnds]] = LRU(1024, "trip_ends", on_cache_lookup)
        self._population_priors: LRU[tuple[int, PriorChoice], tuple[EndsKey, PopulationPrior]] = LRU(
            8, "population_priors", on_cache_lookup
        )
        #: users' destination priors before the trip-length term (one float per segment each; 32 MB in all)
        self._priors: LRU[tuple[int, int, PriorChoice], tuple[tuple[EndsKey, EndsKey], NDArray[np.float64]]] = LRU(
            1024, "destination_priors", on_cache_lookup, weigh=lambda held: held[1].nbytes, max_bytes=32 * 2**20
        )
        self._on_solve = observers.solve

    def trip_ends(self, session: Session, network_id: int, user: str | None) -> NDArray[np.int64]:
        """(n, 2) first and last segments of the stored trips of a user (None: everyone's), cached until a
        newer trip arrives."""
        return self._trip_ends(session, network_id, user)[1]

    def _trip_ends(
        self, session: Session, network_id: int, user: str | None, keys: queries.TripEndKeys | None = None
    ) -> tuple[EndsKey, NDArray[np.int64]]:
        """The cache key (network, user id or −1 for everyone, newest trip id, the network's trip removals — a
        deletion raises it, so every process sees it) and the (n, 2) trip ends in id order. ``keys``: already
        read. A newer trip reads the trips after those held, not all of them again."""
        keys = keys or queries.trip_end_keys(session, network_id=network_id, user=user)
        user_id, newest = -1, keys.newest  # everyone
        if user is not None:
            if keys.user_id is None:
                return (network_id, -2, 0, 0), np.zeros((0, 2), dtype=np.int64)
            user_id, newest = keys.user_id, keys.newest_of_user
        key = (network_id, user_id, int(newest), int(keys.removed))
        owner = user_id if user_id >= 0 else None

        def load() -> _HeldEnds:
            found = queries.whole_trip_ends(session, network_id=network_id, user_id=owner, upto=key[2])
            return _HeldEnds(found.stored, found.ends)

        def extend(held_key: EndsKey, held: _HeldEnds) -> _HeldEnds | None:
            if held_key[3] != key[3] or held_key[2] > key[2]:
                return None  # a trip removed (or an older reading): read them all
            found = queries.whole_trip_ends(
                session, network_id=network_id, user_id=owner, after=held_key[2], upto=key[2]
            )
            if found.stored != held.stored + found.read:
                return None  # a trip with a lower id committed after those held were read: read them all
            return _HeldEnds(found.stored, np.concatenate([held.ends, found.ends]))

        return key, self._ends.get_current((network_id, user_id), key, load, extend).ends

    def prior(
        self,
        session: Session,
        served: ServedNetwork,
        user: str | None,
        origin: int,
        incidents: IncidentEffect | None = None,
        choice: PriorChoice | None = None,
    ) -> NDArray[np.float64]:
        """(m,) P(g | origin, user): the ``PopulationPrior`` of everyone's stored whole trips under ``choice`` (the
        training's, ``Resolved.prior_choice``), the user's own ends added; none on a segment the ``incidents``
        close."""
        choice = choice or PriorChoice()
        keys = queries.trip_end_keys(session, network_id=served.row_id, user=user)  # one query for both
        key, everyone = self._trip_ends(session, served.row_id, None, keys)

        # Everyone's part is the same for every request: kept, keyed like everyone's trip ends.
        def extend(_: EndsKey, held: PopulationPrior) -> PopulationPrior | None:
            n = held.ends.shape[0]
            if everyone.shape[0] < n or not np.array_equal(everyone[:n, 1], held.ends):
                return None
            if not np.array_equal(everyone[:n, 0], held.origins):
                return None
            return held.extended(everyone[n:, 0], everyone[n:, 1])  # the trips held and the new ones after

        population: PopulationPrior = self._population_priors.get_current(
            (served.row_id, choice),
            key,
            lambda: PopulationPrior(served.network, served.segments, everyone[:, 0], everyone[:, 1], choice),
            extend,
        )
        user_key, own = self._trip_ends(session, served.row_id, user, keys)
        # The user's prior changes when their trips or everyone's do: kept at both keys.
        prior: NDArray[np.float64] = self._priors.get_current(
            (served.row_id, user_key[1], choice), (user_key, key), lambda: population.for_user(own[:, 1])
        )
        out = population.for_trip(prior, origin)
        effect = incidents
        if effect is not None and not effect.empty and effect.closed.any():
            open_roads = np.where(effect.closed, 0.0, out)  # no trip ends on a closed road
            total = open_roads.sum()
            if total > 0:
                out = open_roads / total
        return out

    def tracker(self, session: Session, resolved: Resolved, user: str | None, origin: int) -> DestinationTracker:
        """The posterior of a trip that started at segment ``origin`` (Z(o→·) solved once, here), under the
        resolved weights and the user's prior."""
        prior = self.prior(session, resolved.network, user, origin, resolved.incidents, resolved.prior_choice)
        return DestinationTracker(resolved.weights.solver, prior, origin)

    def answer(
        self,
        served: ServedNetwork,
        tracker: DestinationTracker,
        current: int,
        k: int,
        *,
        ending: EndingSoon | None = None,
        driven_m: float = 0.0,
        turn_cost: NDArray[np.float64] | None = None,
        timed: bool = True,
    ) -> DestinationAnswer:
        """The posterior's top-``k`` places and best guess with the car on segment ``current`` after ``driven_m``
        metres (seed Eq. 15; the guess follows the trip's progress with the training's ``ending``), and with the
        weights' ``turn_cost`` the next turn; ``timed``: reported to ``on_solve`` as a destination solve (else the
        caller times it)."""
        started = time.perf_counter()
        posterior = tracker.probability(current)
        guess, chance = best_guess(served.segments, posterior, current, ending, driven_m)
        turns = None if turn_cost is None else next_turns(served, tracker, current, turn_cost)
        if timed:
            self._on_solve("destination", time.perf_counter() - started)
        return DestinationAnswer(places(served.segments, posterior, k), guess, chance, turns)

    def predict(
        self,
        session: Session,
        resolved: Resolved,
        user: str | None,
        trace: Trace,
        k: int,
        times: ServedTimes | None = None,
    ) -> tuple[DestinationAnswer, MatchResult]:
        """The answer for a partial trip (stateless: matched and solved from scratch), and its match. The car is
        where the trace's last piece ends and the trip began where that piece began (a live trip with the same
        points answers alike); with ``times``, the remaining time to the top ``ETA_PLACES`` places at the
        piece's pace, in the band of the last point's time."""
        served = resolved.network
        matched = served.match_trace(trace)
        path = matched.pieces[-1].segments
        started = time.perf_counter()
        tracker = self.tracker(session, resolved, user, int(path[0]))
        driven = float(served.network.length_m[path].sum())
        found = self.answer(
            served, tracker, int(path[-1]), k, ending=resolved.ending, driven_m=driven,
            turn_cost=resolved.weights.planner.turn_cost, timed=False,
        )  # fmt: skip
        self._on_solve("destination", time.perf_counter() - started)
        if times is None:
            return found, matched
        started = time.perf_counter()
        first_t, last_t = float(trace.points[matched.pieces[-1].point_indices[0], 2]), float(trace.points[-1, 2])
        band = times.band(last_t if last_t == last_t else time.time())
        current = int(path[-1])
        pace = times.piece_pace(last_t - first_t, path, current, band)
        goals = [p.segment for p in found.places[:ETA_PLACES]]
        etas = times.remaining(resolved.weights.planner, current, goals, band, pace)
        self._on_solve("eta", time.perf_counter() - started)
        return replace(found, etas=etas), matched
