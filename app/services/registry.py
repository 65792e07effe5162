"""What serves a request: the registry of served networks, weights rows and their landmarks.

Caches (in-process and bounded; a miss recomputes, so any API worker can answer any request):
- per network version (``ServedNetwork``): the turn graph, matchers, spatial indices, fastest/shortest planners
  and the landmarks lent to every weights row's planner;
- per weights row (``ServedWeights``; rows never change, so the id is the key and nothing needs invalidating,
  OSRM's customise step: the same graph, a new metric): the factorised partition solver and the MAP-route
  planner, and a copy per set of incidents in force;
- the network's travel-time models and incident effects.
Which weights row serves a user, the network's travel-time model, incidents and the destination prior's choice are
kept per value of the database's serving generation (``app.db.generation``: one counter that triggers raise on
every write to those tables), read once per request: newly activated weights, a revoked key or a new incident are
picked up by every process at its next request, without a restart.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.db import queries
from app.db.base import utc_now
from app.db.generation import GenerationCache
from app.db.tables import Network, TravelTimesRow, Weights
from app.io.artifacts import decode_travel_times, load_network, read_metadata
from app.memory import pretouch
from app.services.cache import LRU, CacheLimits, Observers
from app.services.networks import NetworkPool
from app.services.times import ServedTimes
from models.errors import ProcabError
from models.matching.cleaning import clean_path
from models.matching.endpoints import Endpoint, endpoint_candidates
from models.matching.hmm import MapMatcher, MatchResult
from models.matching.trace import Trace
from models.maxent.destinations import PriorChoice, SegmentIndex
from models.maxent.graph import TurnGraph
from models.maxent.learning import check_margin, trip_data, trip_log_likelihoods
from models.maxent.margin import MARGIN
from models.maxent.partition import PartitionSolver, TurnGraphOrdering
from models.maxent.progress import EndingSoon
from models.network.features import PER_LENGTH, travel_time_s
from models.network.planning import RoutePlanner, profile_turn_costs
from models.network.roads import RoadNetwork
from models.timing.bands import TimeBands
from models.timing.incidents import IncidentEffect, incident_effect, incident_rewards

log = logging.getLogger(__name__)

#: how far (m) a requested origin or destination may lie from the nearest road
SNAP_RADIUS_M = 200.0
MATCHERS_PER_NETWORK = 4

#: landmarks of the network's lender (``ServedNetwork.lend_landmarks``), and of a row that routes often
LANDMARKS = 12
#: route requests a weights row serves in a process before its planner builds landmarks of its own
#: (``RoutePlanner.build_landmarks``, in the background: 2 × LANDMARKS one-to-all searches and their distances'
#: memory). The lender's landmarks, scaled down to bound a row's costs, are a looser bound, so a personalised
#: route's search settles more segments; only the rows that route often pay for the exact bound, the rest keep
#: the lent one. A live trip's remaining times do not count: they search
#: towards places near the car, and every driver on the road would hold landmarks of their own.
OWN_LANDMARKS_AFTER = 16
#: the share of the weights cache's bytes that rows' own landmarks may take (past it, rows keep the lent ones)
OWN_LANDMARKS_SHARE = 0.25


def _landmark_bytes(row: ServedWeights) -> int:
    """What landmarks of its own take for a row (at most: from and to LANDMARKS landmarks, 8 bytes each)."""
    return 2 * LANDMARKS * row.planner.network.n_segments * 8


class NoSegmentError(ProcabError):
    """A coordinate is too far from any road of the network."""

    def __init__(
        self,
        field: str,
        lon: float,
        lat: float,
        radius_m: float,
        *,
        heading: bool = False,
        extent: tuple[float, float, float, float] | None = None,
    ) -> None:
        which = "any road heading that way" if heading else "any road"
        message = f"{field} [{lon}, {lat}] is more than {radius_m:g} m from {which}"
        if extent is not None:
            west, south, east, north = extent
            inside = west <= lon <= east and south <= lat <= north
            if not inside and west <= lat <= east and south <= lon <= north:
                message += f": it looks like [lat, lon]; coordinates are [lon, lat], here [{lat}, {lon}]"
            elif not inside:
                message += f": the network spans lon {west:.4f}…{east:.4f}, lat {south:.4f}…{north:.4f}"
        super().__init__(message)
        self.field = field


@dataclass
class ServedNetwork:
    """Everything per network version that does not depend on weights."""

    row_id: int
    name: str
    version: str
    graph: TurnGraph
    segments: SegmentIndex
    fastest: RoutePlanner
    shortest: RoutePlanner
    travel_time_s: NDArray[np.float64]
    matchers: queue.Queue[MapMatcher] = field(repr=False)
    #: landmarks for the personalised planners (``lend_landmarks``): built in the background on the newest
    #: population row's costs served here, or until one is, on the first row's (once per network, not per row)
    lender: Future[RoutePlanner] | None = field(default=None, repr=False)
    lender_row: int | None = None
    lender_scope: str | None = None

    @cached_property
    def bbox(self) -> tuple[float, float, float, float]:
        """(west, south, east, north) of every segment's geometry, to 6 decimals (a reduction over all the
        geometry's points, once per network version)."""
        points = self.network.geometry_lonlat
        west, south = points.min(axis=0)
        east, north = points.max(axis=0)
        return (round(float(west), 6), round(float(south), 6), round(float(east), 6), round(float(north), 6))

    @property
    def network(self) -> RoadNetwork:
        return self.graph.network

    def lend_landmarks(self, planner: RoutePlanner) -> None:
        """Bound ``planner``'s searches by the lender's landmarks once they are built (a weights row's planner
        has none of its own: they would cost every new row 2 × LANDMARKS one-to-all searches and their memory; a user's,
        group's or the population's costs are near the population's, so its landmarks, scaled to a lower
        bound, guide all of them: ``RoutePlanner.borrow_landmarks``). Cheap after the first call per planner."""
        lender = self.lender
        if lender is not None and lender.done() and lender.exception() is None:
            planner.borrow_landmarks(lender.result())

    @cached_property
    def per_length_features(self) -> sp.csr_matrix:
        """(m, d) sparse: the features that grow along a segment (``PER_LENGTH``; the others 0) of a turn into
        each segment — the same for every turn into it — so −(this @ θ) is each whole segment's driving cost
        (``models.matching.endpoints.segment_costs``)."""
        features = self.graph.features.values
        per_length = np.isin(np.array(self.graph.feature_names), PER_LENGTH)
        out = np.zeros((self.network.n_segments, features.shape[1]))
        out[self.network.turn_targets] = np.where(per_length, features, 0.0)
        return sp.csr_matrix(out)

    @contextmanager
    def matcher(self) -> Iterator[MapMatcher]:
        """A matcher of its own for the caller (matchers keep search workspaces: one per thread)."""
        matcher = self.matchers.get()
        try:
            yield matcher
        finally:
            self.matchers.put(matcher)

    def match_trace(self, trace: Trace) -> MatchResult:
        """``trace`` map-matched; a ``NoSegmentError`` naming its first point (and where the network lies) when no
        point comes near a road — what predictions and /v1/match answer alike."""
        with self.matcher() as matcher:
            result = matcher.match(trace)
        if not result.pieces:
            lon, lat = float(trace.points[0, 0]), float(trace.points[0, 1])
            raise NoSegmentError("points.0", lon, lat, 50.0, extent=self.network.bbox)
        return result

    def endpoints(
        self,
        field: str,
        lon: float,
        lat: float,
        *,
        bearing: float | None = None,
        bearing_range: float = 45.0,
        radius_m: float = SNAP_RADIUS_M,
    ) -> list[Endpoint]:
        """Where on the road a requested coordinate may be (``models.matching.endpoints.endpoint_candidates``: both
        directions of a street, parallel carriageways, each the coordinate's projection); raises
        ``NoSegmentError`` when no segment within ``radius_m`` qualifies."""
        with self.matcher() as matcher:
            found = endpoint_candidates(matcher.index, lon, lat, radius_m, bearing=bearing, bearing_range=bearing_range)
        if not found:
            raise NoSegmentError(field, lon, lat, radius_m, heading=bearing is not None, extent=self.network.bbox)
        return found


@dataclass
class ServedWeights:
    """Solver state for one weights row."""

    weights_id: int
    scope: str
    scope_key: str
    theta: NDArray[np.float64]
    factorising: Future[PartitionSolver]  # started as the row is built, finished while its first route is searched
    planner: RoutePlanner  # its turn costs are −θ·f (the rewards, negated)
    along_cost: NDArray[np.float64]  # (m,) cost of driving each whole segment (for partial first/last ones)
    ordering: TurnGraphOrdering
    incidents: tuple[int, ...] = ()  # the incidents its costs carry (none: the row as trained)
    searches: int = 0  # route searches its planner served here (``Predictor.search_planner``)
    own_landmarks: Future[None] | None = field(default=None, repr=False)  # its planner's, once asked for

    @property
    def solver(self) -> PartitionSolver:
        """The factorised partition functions (waits for the factorisation if it is still running)."""
        return self.factorising.result()

    @property
    def nbytes(self) -> int:
        """What this row holds in memory (the factors, the costs; the network's share of it —
        ordering, factor pattern, features — is counted once with the network, not here)."""
        arrays = (self.theta, self.along_cost)
        done = self.factorising.done() and self.factorising.exception() is None
        factors = self.factorising.result().nbytes if done else self.ordering.pattern.solver_nbytes  # still running
        return int(sum(a.nbytes for a in arrays) + factors + self.planner.nbytes)


@dataclass(frozen=True)
class Resolved:
    network: ServedNetwork
    weights_or_none: ServedWeights | None  # None: the network has no trained weights yet (fastest/shortest only)
    served_from: str  # "user", "attribute", "group" or "population" ("" without weights)
    incidents: IncidentEffect | None = None  # in force when it was resolved (already on the weights' costs)
    travel_times_id: int | None = None  # the network's active travel-time model when it was resolved (None: posted)
    #: the destination prior's bandwidth and weight of a driver's own ends, as the active population row's
    #: training chose them
    prior_choice: PriorChoice = field(default_factory=PriorChoice)
    #: how far the best guess follows the trip's progress toward the car (None: trained before it was chosen)
    ending: EndingSoon | None = None
    #: why the requested user is served weights that are not their own: "unknown_user" (no such user in the
    #: database), "not_trained" (no weights of their own yet); None when they are (or no user was asked)
    fallback: str | None = None

    @property
    def weights(self) -> ServedWeights:
        """The served weights; a 404 naming the missing training when there are none."""
        if self.weights_or_none is None:
            raise queries.NotFoundError("no trained weights for this network yet (run `procab train`)")
        return self.weights_or_none


def _weights_for(session: Session, network_id: int, user: str | None) -> tuple[int, str, str, str | None]:
    """``queries.active_weights_id_for_user`` and the ``Resolved.fallback`` it implies."""
    weights_id, scope, key = queries.active_weights_id_for_user(session, network_id=network_id, user=user)
    fallback = None
    if user is not None and scope != "user":
        fallback = "not_trained" if queries.user_known(session, external_id=user) else "unknown_user"
    return weights_id, scope, key, fallback


class Registry:
    """The served networks and weights rows of one API process, and what resolves a request to them.
    Thread-safe: FastAPI runs the sync handlers on a thread pool."""

    def __init__(self, data_dir: Path, limits: CacheLimits, observers: Observers) -> None:
        self.data_dir = data_dir
        self._on_lookup = on_cache_lookup = observers.cache_lookup
        #: loaded once per version, off the request threads, within ``networks_memory_mb`` (``app.services.networks``)
        self.networks = NetworkPool(
            self._load_network,
            max_bytes=int(limits.networks_memory_mb * 2**20),
            wait_s=limits.network_wait_s,
            idle_s=limits.network_idle_s,
            on_evict=self._forget_network,
        )
        self._extents: dict[int, tuple[float, float, float, float]] = {}
        self._weights: LRU[int, ServedWeights] = LRU(
            limits.weights_capacity,
            "weights",
            on_cache_lookup,
            weigh=lambda row: row.nbytes,
            max_bytes=int(limits.weights_memory_mb * 2**20),
        )
        #: the weights row served for each (network, scope, key): the row a retraining replaced is dropped
        self._current_rows: dict[tuple[int, str, str], int] = {}
        self._residual_graphs: LRU[tuple[int, int], TurnGraph] = LRU(8, "residual_graph", on_cache_lookup)
        self._times: LRU[tuple[int, int | None, tuple[int, ...]], ServedTimes] = LRU(8, "travel_times", on_cache_lookup)
        self._effects: LRU[tuple[int, ...], IncidentEffect] = LRU(16, "incidents", on_cache_lookup)
        self._incident_weights: LRU[tuple[int, tuple[int, ...]], ServedWeights] = LRU(
            256,
            "incident_weights",
            on_cache_lookup,
            weigh=lambda row: row.nbytes,
            max_bytes=int(limits.weights_memory_mb * 2**19),
        )
        self._on_solve = observers.solve
        self._factorise = ThreadPoolExecutor(max_workers=2, thread_name_prefix="procab-factorise")
        self._pretouch, self.pretouched = limits.pretouch, 0
        #: lookups from the tables the serving generation watches (keys, weights pointers, travel times, incidents)
        self.serving = GenerationCache()

    def network_row(self, session: Session, name: str | None) -> Network:
        """The network a request names, or the only one served when it names none (kept per serving
        generation: a network imported or removed raises it). The row is detached: read it, do not change it."""
        return self.serving.get(session, ("network", name), lambda: self._network_row(session, name))

    def network_row_by_id(self, session: Session, network_id: int) -> Network:
        """A network's row by id (kept per serving generation, detached: read it, do not change it)."""

        def load() -> Network:
            row = session.get(Network, network_id)
            if row is None:
                raise queries.NotFoundError(f"network {network_id} does not exist")
            return row

        return self.serving.get(session, ("network-id", network_id), load)

    def _network_row(self, session: Session, name: str | None) -> Network:
        if name is not None:
            return queries.get_network(session, name=name)
        names = session.scalars(select(Network.name).distinct()).all()
        if len(names) != 1:
            known = ", ".join(sorted(names)) or "none"
            raise queries.NotFoundError(f"say which network: this deployment serves {known}")
        return queries.get_network(session, name=names[0])

    def network(self, row: Network) -> ServedNetwork:
        """The served network of ``row``: loaded once on the pool's loader thread (a request waits for it up to
        the pool's wait, then answers 503 NetworkLoading; one that does not fit, 503 NetworkCapacity)."""
        loaded = self.networks.loaded(row.id)
        self._on_lookup("network", loaded is not None)
        if loaded is not None:
            self.networks.request(row)  # marks it used
            return loaded  # type: ignore[return-value]
        return self.networks.get(row)  # type: ignore[return-value]

    def extent(self, row: Network) -> tuple[float, float, float, float]:
        """(west, south, east, north) of a network's geometry, to 6 decimals, from its artifact's metadata
        (kept per version: listing networks loads none of them)."""
        found = self._extents.get(row.id)
        if found is None:
            bbox = read_metadata(self.data_dir, row.name, row.version).get("bbox")
            found = tuple(round(float(v), 6) for v in bbox) if bbox else self.network(row).bbox  # type: ignore[assignment]
            self._extents[row.id] = found  # type: ignore[assignment]
        return found  # type: ignore[return-value]

    def _forget_network(self, row_id: int, served: object) -> None:
        """What this process keeps of an evicted network: its weights rows' solver state (their planners hold
        the network), residual graphs and travel times."""
        if not isinstance(served, ServedNetwork):
            return
        network = served.network
        for cache in (self._weights, self._incident_weights):
            cache.pop_where(lambda row: row.planner.network is network)
        self._residual_graphs.pop_where(lambda graph: graph.network is network)
        self._times.pop_where(lambda times: times.network is network)

    def _load_network(self, row: Network) -> ServedNetwork:
        artifact = load_network(self.data_dir, row.name, row.version)
        network = artifact.network
        seconds = travel_time_s(network)
        matchers: queue.Queue[MapMatcher] = queue.Queue()
        for _ in range(MATCHERS_PER_NETWORK):
            matcher = MapMatcher(network)
            # The candidate grids for matching and for snapping a requested coordinate (tens of ms each),
            # built now rather than in the first requests that borrow each matcher.
            for radius in (matcher.config.radius_m, SNAP_RADIUS_M):
                matcher.index._grid(radius)
            matchers.put(matcher)
        served = ServedNetwork(
            row_id=row.id,
            name=row.name,
            version=row.version,
            graph=TurnGraph(network, artifact.features),
            segments=SegmentIndex(network),
            fastest=RoutePlanner(network, profile_turn_costs(network, "fastest", seconds)),
            shortest=RoutePlanner(network, profile_turn_costs(network, "shortest", seconds)),
            travel_time_s=seconds,
            matchers=matchers,
        )
        served.per_length_features  # noqa: B018  (computed at load, not on a user's first request)
        return served

    def warm(self, session: Session, row: Network) -> None:
        """Before serving: load a network and the weights row that serves users unknown to it, and (with
        ``pretouch``) touch as much memory as the weights cache may take for the network's active rows (each
        the size of that one), within the cache's cap, so that new rows do not fault pages in on the request
        path (``app.memory``)."""
        try:
            resolved = self.resolve(session, row, None)  # loads the network first
        except queries.NotFoundError:  # not trained yet: the network alone is loaded
            return
        if self._pretouch:
            rows = min(queries.count_active_weights(session, network_id=row.id), self._weights.capacity)
            wanted = min(rows * resolved.weights.nbytes, self._weights.max_bytes or 0)
            self.pretouched += pretouch(max(wanted - self.pretouched, 0))

    def weights(self, served: ServedNetwork, weights_id: int, session: Session) -> ServedWeights:
        """Solver state of a weights row, loaded from the database only on a cache miss."""

        def build() -> ServedWeights:
            row = session.get(Weights, weights_id)
            if row is None:
                raise queries.NotFoundError(f"weights {weights_id} do not exist")
            theta = np.asarray(row.theta, dtype=np.float64)
            if list(row.feature_names) != list(served.graph.feature_names):
                raise ProcabError(f"weights {row.id} were learned on other features than network {served.name}")
            if row.segment_rewards is not None and len(row.segment_rewards) != 8 * served.network.n_segments:
                raise ProcabError(f"weights {row.id} carry residuals for another network than {served.name}")
            graph = self._row_graph(served, row, session)
            # Served only inside the convergence margin. A fit never writes anything else and stores the bound
            # it certified; a row without one (written before the margin existed) is checked here.
            bound = (row.metrics or {}).get("spectral_radius_bound")
            if bound is None or not bound <= MARGIN:
                check_margin(graph, theta)
            rewards = graph.rewards(theta)
            # The factorisation (compiled, without the GIL) runs beside the planner's setup and the first
            # route's search: only the route's probability waits for it.
            factorising = self._factorise.submit(self._timed_factorisation, graph.ordering, rewards)
            # No landmark set per row (2 × LANDMARKS one-to-all searches each): the network's, built on the
            # newest population row's costs, is lent to every row's planner (``ServedNetwork.lend_landmarks``).
            # Until a population row is served, the first row's costs build it: a fleet whose every driver has
            # weights of their own never asks for the population's row, and its searches went unguided.
            planner = RoutePlanner(served.network, -rewards, landmarks=0)
            newer_population = row.scope == "population" and (
                served.lender_scope != "population" or served.lender_row is None or row.id > served.lender_row
            )
            if served.lender is None or newer_population:
                served.lender_row, served.lender_scope = row.id, row.scope
                served.lender = self._factorise.submit(RoutePlanner, served.network, -rewards, landmarks=LANDMARKS)
            # The part of a turn's cost that grows along the entered segment (features only: a residual is
            # earned by entering the segment at all), for routes that start or end part-way along one.
            along = -(served.per_length_features @ theta)
            return ServedWeights(row.id, row.scope, row.scope_key, theta, factorising, planner, along, graph.ordering)

        weights = self._weights.get_or_create(weights_id, build)
        self._supersede(served, weights)
        return weights

    def _supersede(self, served: ServedNetwork, weights: ServedWeights) -> None:
        """One version of each scope and key per network: once a retraining's row is served, the row it replaced
        leaves this process's caches (with its incident variants; a request still holding it finishes with it),
        instead of ageing out of the weights cache one retraining after another."""
        key = (served.row_id, weights.scope, weights.scope_key)
        previous = self._current_rows.get(key)
        if previous == weights.weights_id:
            return
        self._current_rows[key] = weights.weights_id
        if previous is not None:
            self._weights.pop(previous)
            self._incident_weights.pop_where(lambda row: row.weights_id == previous)

    def _row_graph(self, served: ServedNetwork, row: Weights, session: Session) -> TurnGraph:
        """The graph a weights row's θ goes with: the network's, with the per-segment residuals it was fitted on
        top of (the run's population row's), whose graph every row of the run shares."""
        carrier = row.id if row.segment_rewards is not None else row.residuals_from
        if carrier is None:
            return served.graph
        return self._residual_graphs.get_or_create(
            (served.row_id, carrier),
            lambda: served.graph.with_segment_rewards(queries.segment_rewards_of(session, row)),
        )

    def type_log_likelihoods(
        self, session: Session, served: ServedNetwork, rows: Sequence[Weights], paths: Sequence[NDArray[np.int64]]
    ) -> NDArray[np.float64]:
        """(K,) Σ_i log P(ζ_i | θ_k) of segment paths under each latent type's weights row, on the rows' cached
        factorisations (``models.maxent.driver_types``: the likelihood a driver's type posterior is made of)."""
        out = np.zeros(len(rows))
        if not paths:
            return out
        trips = trip_data(served.graph, [clean_path(served.network, np.asarray(p, dtype=np.int64)) for p in paths])
        for k, row in enumerate(rows):
            solver = self.weights(served, row.id, session).solver
            graph = self._row_graph(served, row, session)
            out[k] = float(trip_log_likelihoods(graph, np.asarray(row.theta), trips, solver=solver).sum())
        return out

    def _timed_factorisation(self, ordering: TurnGraphOrdering, rewards: NDArray[np.float64]) -> PartitionSolver:
        started = time.perf_counter()
        solver = PartitionSolver(ordering, rewards)
        self._on_solve("factorise", time.perf_counter() - started)
        return solver

    def times(self, session: Session, resolved: Resolved) -> ServedTimes:
        """The network's durations: its active learned travel times when the request was resolved (a new
        ``procab speeds build`` raises the serving generation, so it serves at once in every process), else its
        posted speeds; with the incidents in force when the request was resolved."""
        served = resolved.network
        row_id = resolved.travel_times_id
        effect = resolved.incidents if resolved.incidents is not None else self.incidents(session, served)

        def load() -> ServedTimes:
            times = ServedTimes(served.network, served.travel_time_s, posted_fastest=served.fastest, effect=effect)
            if row_id is None:
                return times
            row = session.get(TravelTimesRow, row_id)
            assert row is not None
            bands = TimeBands(row.timezone, tuple(row.hour_edges))
            times.row_id, times.model = row_id, decode_travel_times(row.model, bands, served.network)
            return times

        return self._times.get_or_create((served.row_id, row_id, effect.key), load)

    def resolve(
        self, session: Session, network: str | Network | None, user: str | None, *, need_weights: bool = True
    ) -> Resolved:
        """What serves ``user`` on a network (its row, or its name, or None while only one is served).
        ``need_weights=False``: a network with no trained weights yet resolves too (``Resolved.weights``
        then answers 404; fastest and shortest routes need none)."""
        row = network if isinstance(network, Network) else self.network_row(session, network)
        served = self.network(row)
        effect = self.incidents(session, served)
        times_id = self.serving.get(
            session, ("travel_times", row.id), lambda: queries.active_travel_times_id(session, network_id=row.id)
        )
        try:
            weights_id, served_from, _, fallback = self.serving.get(
                session, ("weights", row.id, user), lambda: _weights_for(session, row.id, user)
            )
        except queries.NotFoundError:
            if need_weights:
                raise
            return Resolved(served, None, "", effect, times_id)
        weights = self.weights(served, weights_id, session)
        if not effect.empty:
            weights = self._weights_with(served, weights, effect)
        served.lend_landmarks(weights.planner)
        choice = self.serving.get(
            session, ("prior_choice", row.id), lambda: queries.destination_prior_choice(session, network_id=row.id)
        )
        ending = self.serving.get(
            session, ("ending", row.id), lambda: queries.destination_ending(session, network_id=row.id)
        )
        return Resolved(served, weights, served_from, effect, times_id, choice, ending, fallback)

    def incidents(self, session: Session, served: ServedNetwork) -> IncidentEffect:
        """The effect of the network's incidents in force now: those not yet ended are kept per serving
        generation (an incident added, changed or deleted raises it) and picked by time on every request, so
        one that starts or ends changes what is served at the next request; the effect is cached by their ids."""
        now = utc_now()
        upcoming = self.serving.get(
            session,
            ("incidents", served.row_id),
            lambda: queries.open_incidents(session, network_id=served.row_id, at=now),
        )
        ids = [i for i, starts, ends in upcoming if starts <= now < ends]
        key = (served.row_id, *sorted(ids))

        def load() -> IncidentEffect:
            found = queries.incidents_by_id(session, ids=ids) if ids else []
            return incident_effect(served.network.n_segments, ((i.id, i.kind, i.factor, i.segments) for i in found))

        return self._effects.get_or_create(key, load)

    def _weights_with(self, served: ServedNetwork, base: ServedWeights, effect: IncidentEffect) -> ServedWeights:
        """A weights row's solver state with incidents on its costs (``models.timing.incidents``)."""

        def build() -> ServedWeights:
            names = list(served.graph.feature_names)
            time_weight = float(base.theta[names.index("time_min")]) if "time_min" in names else 0.0
            time_feature = served.graph.features.values[:, names.index("time_min")] if "time_min" in names else 0.0
            rewards = incident_rewards(
                -base.planner.turn_cost, served.network.turn_targets, effect, time_weight, np.asarray(time_feature)
            )
            factorising = self._factorise.submit(self._timed_factorisation, base.ordering, rewards)
            planner = RoutePlanner(served.network, -rewards, landmarks=0)
            return ServedWeights(
                base.weights_id,
                base.scope,
                base.scope_key,
                base.theta,
                factorising,
                planner,
                base.along_cost,
                base.ordering,
                incidents=effect.key,
            )

        return self._incident_weights.get_or_create((base.weights_id, effect.key), build)

    def search_planner(self, weights: ServedWeights) -> RoutePlanner:
        """The row's planner, for one more route request's search: at the ``OWN_LANDMARKS_AFTER``-th its own
        landmarks are built in the background (and the row weighed again in its cache once they are), within
        ``OWN_LANDMARKS_SHARE`` of the weights cache (else asked again after as many more)."""
        weights.searches += 1
        if weights.own_landmarks is None and weights.searches >= OWN_LANDMARKS_AFTER:
            held = sum(
                _landmark_bytes(row)
                for row in self._weights.values() + self._incident_weights.values()
                if row.own_landmarks is not None
            )
            if held + _landmark_bytes(weights) <= OWN_LANDMARKS_SHARE * (self._weights.max_bytes or 0):
                weights.own_landmarks = self._factorise.submit(self._build_landmarks, weights)
            else:
                weights.searches = 0
        return weights.planner

    def _build_landmarks(self, weights: ServedWeights) -> None:
        try:
            weights.planner.build_landmarks(LANDMARKS)
        except Exception:  # the lent bound stays: the same routes, more search
            log.exception("landmarks of weights row %s failed", weights.weights_id)
            return
        # Weighed again where it is cached: its landmarks count now.
        if weights.incidents:
            key = (weights.weights_id, weights.incidents)
            if self._incident_weights.get(key) is weights:
                self._incident_weights.put(key, weights)
        elif self._weights.get(weights.weights_id) is weights:
            self._weights.put(weights.weights_id, weights)

    def forget_weights(self, weights_ids: Sequence[int]) -> None:
        """Drop the solver state of weights rows (their user was deleted)."""
        for weights_id in weights_ids:
            self._weights.pop(weights_id)

    def cache_sizes(self) -> dict[str, tuple[int, int]]:
        """(entries, bytes) of the loaded networks and of the weights rows' solver state."""
        status = self.networks.status()
        return {"networks": (len(status.loaded), status.nbytes), "weights": (len(self._weights), self._weights.nbytes)}

    def shutdown(self) -> None:
        self.networks.shutdown()
        self._factorise.shutdown(wait=False, cancel_futures=True)
