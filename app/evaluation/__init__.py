"""``procab evaluate``: train every model on one part of the trips, score them on the rest, write a report.

Trips come from a GPS file (map-matched here) or from planted drivers with known weights (either generator
of ``models.evaluation.drivers``). The split is by time (the earliest share trains), by user, or at random, all
seeded. The report has the seed's tables — route prediction (Table 2), Markov models by destination grid
against travel time and MaxEnt (Table 3), destination error against the share of the trip seen (Fig. 4) —
as ``report.md``, every number in ``metrics.json``, and PNG plots.
"""

from __future__ import annotations

import json
import math
import time
from collections import Counter
from collections.abc import Callable, Hashable, Iterable, Sequence
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.evaluation.personal import driver_signal, dropoff_signal, signal_metrics, signal_report
from app.jobs.executors import Executor, LocalExecutor
from app.matching import match_traces
from models.errors import ProcabError
from models.evaluation.baselines import (
    BoltzmannActions,
    FixedCostRoutes,
    MarkovDestinations,
    MarkovRoutes,
    MaxMarginPlanning,
    Predestination,
)
from models.evaluation.drivers import planted_attribute_drivers, planted_drivers, simulate_trips
from models.evaluation.metrics import TRIP_FRACTIONS
from models.evaluation.personal import DriverSignal
from models.evaluation.predictors import (
    DestinationPredictor,
    LabelledTrips,
    MaxEntAttributes,
    MaxEntDestinations,
    MaxEntPerUser,
    MaxEntPopulation,
    MaxEntTypes,
    RoutePredictor,
    WeightsPredictor,
)
from models.evaluation.scores import DestinationScores, RouteScores, score_destinations, score_routes
from models.evaluation.trivial import CurrentPosition, DeadReckoning
from models.matching.cleaning import clean_path
from models.matching.hmm import MatchResult, SegmentGeometryIndex
from models.matching.trace import Trace
from models.maxent.destinations import SegmentIndex
from models.maxent.graph import TurnGraph
from models.maxent.learning import FitMany
from models.network.features import travel_time_s
from models.network.roads import RoadNetwork
from models.timing.bands import TimeBands
from models.timing.model import fit_travel_times
from models.timing.scoring import METHODS as DURATION_METHODS
from models.timing.scoring import (
    Calibration,
    CasePrediction,
    DurationCase,
    DurationScores,
    cut_trip,
    predict_case,
    record,
)
from models.timing.traversals import Traversals, path_positions, plausible, trace_traversals

SPLITS = ("time", "user", "random")
#: the models ``evaluate`` can run ("markov" is the route and the destination models; planted runs add the oracle).
#: The trivial answers — fastest route, current position, dead reckoning — are rows of every report.
MODELS = (
    "fastest",
    "shortest",
    "markov",
    "boltzmann",
    "max-margin",
    "maxent",
    "maxent-features",
    "maxent-user",
    "predestination",
    "maxent-types",
    "maxent-attributes",
)
#: what runs unless ``models`` says otherwise: types (EM, several fits per K) and attributes (drivers with
#: attributes) are asked for by name, or come with the planted populations that plant them
DEFAULT_MODELS = MODELS[:-2]
GENERATORS = ("maxent", "noisy_cost")
#: planted populations: demographic groups given to the models; latent types (groups hidden: every trip's group
#: is "default"); drivers whose age and vehicle drive their weights (``planted_attribute_drivers``)
POPULATIONS = ("groups", "types", "attributes")
#: the newest timed training trips whose cut cases calibrate the trip-duration predictions
CALIBRATION_TRIPS = 200
Say = Callable[[str], None]
#: (share of the work done, what is being done) — a progress bar's feed (``app.cli.common.Progress``)
OnProgress = Callable[[float, str], None]


class EvaluationError(ProcabError):
    """The evaluation cannot run as asked (too few trips, no times for a time split, …)."""


@dataclass(frozen=True)
class EvaluationTrip:
    """One trip to train or test on: its segment path, driver, group and start time (epoch s; NaN if none)."""

    trip: str
    path: NDArray[np.int64]
    user: Hashable
    group: Hashable
    start: float
    #: for timed GPS trips: the fixes' times and positions along ``path`` (n,), and the whole segments' times
    times: NDArray[np.float64] | None = None
    positions: NDArray[np.float64] | None = None
    traversals: Traversals | None = None
    #: the driver's attributes (``users import`` columns; planted: age and vehicle)
    attributes: dict[str, Any] | None = None


@dataclass(frozen=True)
class EvaluationConfig:
    """What the evaluation trains and how it scores."""

    split: str = "time"
    seed: int = 0
    test_share: float = 0.2
    #: destination grids (cells a side) of the Markov route models, as the seed's Table 3
    markov_grids: tuple[int, ...] = (1, 3, 5, 10, 30)
    predestination_cell_m: float = 1000.0
    #: training trips the two learned-cost baselines see (each costs a tree search per trip and step)
    baseline_trips: int = 150
    #: users with at least this many training trips are summarised apart (per-user against population)
    frequent_user_trips: int = 20
    #: the per-driver signal test (``models.evaluation.personal``) over drivers with at least this many training
    #: trips and a test trip (0: no test), at most ``signal_drivers`` of them (None: all)
    signal_min_trips: int = 10
    signal_drivers: int | None = None
    fractions: tuple[float, ...] = TRIP_FRACTIONS
    models: tuple[str, ...] = DEFAULT_MODELS
    #: remove one-segment matching spurs from the training paths (``models.matching.cleaning``)
    clean: bool = True
    #: timed trips: score their total time from these shares of it (``models.timing.scoring``), local time here
    duration_fractions: tuple[float, ...] = (0.25, 0.5, 0.75)
    timezone: str = "UTC"

    def __post_init__(self) -> None:
        unknown = sorted(set(self.models) - set(MODELS))
        if unknown:
            raise EvaluationError(f"unknown models {', '.join(unknown)}: choose from {', '.join(MODELS)}")
        if not self.models:
            raise EvaluationError("name at least one model to evaluate")
        if self.signal_min_trips < 0 or (self.signal_drivers is not None and self.signal_drivers < 1):
            raise EvaluationError("the signal test needs a non-negative trip count and at least one driver")


# ---- trips -------------------------------------------------------------------------------------------------


def trips_from_traces(
    network: RoadNetwork,
    traces: Sequence[Trace],
    *,
    group_by: str | None = None,
    workers: int | None = None,
    say: Say | None = None,
    on_progress: OnProgress | None = None,
) -> tuple[list[EvaluationTrip], dict[str, int]]:
    """Map-match traces and keep the longest matched piece of each (≥ 2 segments). A driver's group is their
    most frequent value of the trace tag ``group_by`` (e.g. Porto's CALL_TYPE), else everyone is in 'all'.
    ``on_progress`` hears of every matched trace."""
    say = say or (lambda message: None)
    if group_by is not None and traces and not any(group_by in trace.tags for trace in traces):
        known = sorted({key for trace in traces for key in trace.tags})
        raise EvaluationError(f"no trace has the tag {group_by!r} (tags: {', '.join(known) or 'none'})")
    say(f"matching {len(traces):,} traces onto {network.n_segments:,} segments")
    kept: list[tuple[Trace, NDArray[np.int64], tuple[Any, ...]]] = []
    unmatched = short = 0
    index = SegmentGeometryIndex(network)
    for k, (trace, matched) in enumerate(zip(traces, match_traces(network, traces, workers=workers), strict=True)):
        if on_progress is not None:
            on_progress((k + 1) / len(traces), f"matching ({k + 1}/{len(traces)} trips)")
        if not matched.pieces:
            unmatched += 1
        elif matched.segments.shape[0] < 2:
            short += 1
        else:
            kept.append((trace, matched.segments, _timing(network, index, trace, matched, len(kept))))
    votes: dict[str, Counter[str]] = {}
    for trace, _, _ in kept:
        user = trace.user or f"trip:{trace.trip}"
        votes.setdefault(user, Counter())[trace.tags.get(group_by or "", "")] += 1
    group_of = {user: (count.most_common(1)[0][0] or "none") if group_by else "all" for user, count in votes.items()}
    trips = []
    for trace, path, timing in kept:
        user = trace.user or f"trip:{trace.trip}"
        start = float(trace.points[0, 2]) if trace.n_points else math.nan
        trips.append(EvaluationTrip(trace.trip, path, user, group_of[user], start, *timing))
    stats = {"traces": len(traces), "matched": len(trips), "off_map": unmatched, "one_segment": short}
    say(f"matched {len(trips):,} trips ({unmatched:,} off the map, {short:,} on one segment)")
    return trips, stats


def _timing(
    network: RoadNetwork, index: SegmentGeometryIndex, trace: Trace, matched: MatchResult, number: int
) -> tuple[Any, ...]:
    """(times, positions along the longest piece, its whole segments' traversals), or Nones if untimed."""
    times = trace.points[:, 2]
    if not np.isfinite(times).all():
        return None, None, None
    piece = max(matched.pieces, key=lambda p: p.point_indices.shape[0])
    kept = piece.point_indices
    positions = path_positions(
        network.length_m, piece.segments, matched.point_segment[kept], matched.point_offset[kept]
    )
    xy = index.to_xy(trace.points[:, :2])
    found = trace_traversals(
        network.length_m, xy, times, [(piece.segments, kept)], matched.point_segment, matched.point_offset, trip=number
    )
    return times[kept], positions, found.subset(plausible(found, network.length_m))


def planted_trips(
    graph: TurnGraph,
    generator: str,
    seed: int,
    *,
    groups: int = 3,
    users_per_group: int = 6,
    trips_per_user: int = 40,
    group_spread: float = 0.35,
    user_spread: float = 0.35,
    population: str = "groups",
) -> tuple[list[EvaluationTrip], dict[Hashable, NDArray[np.float64]]]:
    """Trips of simulated drivers with known weights (``models.evaluation.drivers``): the trips and each driver's θ.
    Start times are the simulation order, one trip per driver per "day". ``population`` (``POPULATIONS``):
    "groups" — ``groups`` demographic groups, given to the models; "types" — ``groups`` latent types far apart
    (spread 1.2, drivers 0.05 around their type), their labels hidden (every trip's group is "default");
    "attributes" — ``groups × users_per_group`` drivers whose age and vehicle drive their weights, the
    attributes on every trip."""
    if generator not in GENERATORS:
        raise EvaluationError(f"unknown generator {generator!r}: use one of {', '.join(GENERATORS)}")
    if population not in POPULATIONS:
        raise EvaluationError(f"unknown population {population!r}: use one of {', '.join(POPULATIONS)}")
    rng = np.random.default_rng(seed)
    if population == "attributes":
        drivers = planted_attribute_drivers(graph, groups * users_per_group, rng)
    else:
        spreads = (1.2, 0.05) if population == "types" else (group_spread, user_spread)
        _, _, drivers = planted_drivers(
            graph, groups, users_per_group, rng, group_spread=spreads[0], user_spread=spreads[1]
        )
    simulated = simulate_trips(graph, drivers, trips_per_user, rng, generator=generator)
    attributes = {driver.user: driver.attributes or None for driver in drivers}
    trips = [
        EvaluationTrip(
            f"sim-{i}",
            t.segments,
            t.user,
            "default" if population == "types" else t.group,
            float(i % trips_per_user) * 86400.0 + i,
            attributes=attributes[t.user],
        )
        for i, t in enumerate(simulated)
        if t.segments.shape[0] >= 2
    ]
    return trips, {driver.user: driver.theta for driver in drivers}


def split_trips(
    trips: Sequence[EvaluationTrip], how: str, seed: int, test_share: float = 0.2
) -> tuple[NDArray, NDArray]:
    """(train, test) trip indices: ``time`` — the earliest (1 − test_share) by start time train;
    ``user`` — whole drivers, drawn at random, are tested until test_share of the trips is reached;
    ``random`` — a seeded shuffle."""
    n = len(trips)
    if n < 5:
        raise EvaluationError(f"{n} usable trips are too few to evaluate (need at least 5)")
    if not 0.0 < test_share < 1.0:
        raise EvaluationError("the test share must lie strictly between 0 and 1")
    n_test = max(1, round(test_share * n))
    rng = np.random.default_rng(seed)
    if how == "time":
        starts = np.array([t.start for t in trips])
        if np.isnan(starts).any():
            raise EvaluationError("a time split needs every trip's start time; use --split user or random")
        order = np.lexsort((np.arange(n), starts))
        return np.sort(order[: n - n_test]), np.sort(order[n - n_test :])
    if how == "random":
        order = rng.permutation(n)
        return np.sort(order[n_test:]), np.sort(order[:n_test])
    if how == "user":
        users = list(dict.fromkeys(t.user for t in trips))
        if len(users) < 2:
            raise EvaluationError("a user split needs at least 2 drivers")
        test_users: set[Hashable] = set()
        count = 0
        per_user = Counter(t.user for t in trips)
        for i in rng.permutation(len(users)):
            if count >= n_test or len(test_users) == len(users) - 1:
                break
            test_users.add(users[i])
            count += per_user[users[i]]
        test = np.array([i for i, t in enumerate(trips) if t.user in test_users], dtype=np.int64)
        train = np.array([i for i, t in enumerate(trips) if t.user not in test_users], dtype=np.int64)
        return train, test
    raise EvaluationError(f"unknown split {how!r}: use one of {', '.join(SPLITS)}")


def labelled(trips: Sequence[EvaluationTrip], index: Iterable[int]) -> LabelledTrips:
    chosen = [trips[i] for i in index]
    return LabelledTrips([t.path for t in chosen], [t.user for t in chosen], [t.group for t in chosen])


# ---- models and scoring ----------------------------------------------------------------------------------


@dataclass
class Evaluation:
    """Everything the report shows: per model, per-trip scores; how long each model took."""

    meta: dict[str, Any]
    routes: list[RouteScores] = field(default_factory=list)
    destinations: list[DestinationScores] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)
    frequent: NDArray[np.bool_] | None = None  # test trips of users with many training trips
    fitted: dict[str, Any] = field(default_factory=dict)
    durations: dict[float, DurationScores] = field(default_factory=dict)  # by share of the trip seen
    signal: DriverSignal | None = None  # the per-driver signal test, when drivers qualified
    dropoffs: list[dict[str, Any]] = field(default_factory=list)  # its drop-off habits rows


def evaluate(
    graph: TurnGraph,
    trips: Sequence[EvaluationTrip],
    config: EvaluationConfig,
    *,
    truth: dict[Hashable, NDArray[np.float64]] | None = None,
    executor: Executor | None = None,
    meta: dict[str, Any] | None = None,
    say: Say | None = None,
    on_progress: OnProgress | None = None,
) -> Evaluation:
    """Split, fit every model on the training trips, score the test trips. ``truth`` (planted drivers' θ)
    adds the oracle rows. Stages go to ``on_progress`` with the share of fits and scorings done when it is
    given, else to ``say``."""
    if on_progress is not None:
        steps = {"done": 0, "total": 20}  # made exact once the models are known

        def say(message: str) -> None:  # every stage but a fit's own lines is a step
            if not message.startswith("  "):
                steps["done"] += 1
            on_progress(min(steps["done"] / steps["total"], 1.0), message.strip())

    else:
        say = say or (lambda message: None)
    train_index, test_index = split_trips(trips, config.split, config.seed, config.test_share)
    train, test = labelled(trips, train_index), labelled(trips, test_index)
    if config.clean:  # every model learns from training paths without matching spurs; test paths stay as matched
        train = LabelledTrips([clean_path(graph.network, p) for p in train.paths], train.users, train.groups)
    per_user = Counter(train.users)
    frequent = np.array([per_user[u] >= config.frequent_user_trips for u in test.users], dtype=bool)
    result = Evaluation(
        meta={
            **(meta or {}),
            "config": asdict(config),
            "network": {"segments": graph.network.n_segments, "turns": graph.network.n_turns},
            "train_trips": len(train),
            "test_trips": len(test),
            "train_users": len(per_user),
            "test_users": len(set(test.users)),
            "frequent_user_test_trips": int(frequent.sum()),
        },
        frequent=frequent,
    )
    result.meta["periods"] = _periods(trips, train_index, test_index)
    say(f"split by {config.split}: {len(train):,} training trips, {len(test):,} test trips")
    executor = executor or LocalExecutor(1)

    def timed(name: str, work: Callable[[], Any]) -> Any:
        started = time.perf_counter()
        value = work()
        result.seconds[name] = result.seconds.get(name, 0.0) + time.perf_counter() - started
        return value

    def throttled(label: str) -> Callable[[str], None]:
        """Progress lines of one fit, a new stage at once and iterations at most every 5 s."""
        last: dict[str, Any] = {"at": 0.0, "level": ""}

        def tell(stage: str) -> None:
            now, level = time.perf_counter(), stage.split(":")[0] if ":" in stage else ""
            if level != last["level"] or now - last["at"] >= 5.0:
                last.update(at=now, level=level)
                say(f"  {label}: {stage}")

        return tell

    per_user_say = throttled("MaxEnt (per user)")

    def per_user_progress(stage: str, fraction: float) -> None:
        per_user_say(stage)

    with ExitStack() as stack:
        bound: dict[int, FitMany] = {}

        def fits_on(fit_graph: TurnGraph) -> FitMany:
            """The executor bound to the graph member fits run on (the population's, with its residuals)."""
            if id(fit_graph) not in bound:
                bound[id(fit_graph)] = stack.enter_context(executor.bind(fit_graph))
            return bound[id(fit_graph)]

        population = MaxEntPopulation(progress=throttled("MaxEnt (population)"))
        features_only = MaxEntPopulation("MaxEnt (population, features only)", residuals=False)
        per_user_model = MaxEntPerUser(
            seed=config.seed, fit_many=fits_on, progress=per_user_progress, population=population
        )
        chosen = set(config.models)
        sample, seed = config.baseline_trips, config.seed
        candidates: list[tuple[str, RoutePredictor]] = [
            ("fastest", FixedCostRoutes.fastest()),
            ("shortest", FixedCostRoutes.shortest()),
            *(("markov", MarkovRoutes(order, grid)) for order in (1, 2) for grid in config.markov_grids),
            ("boltzmann", BoltzmannActions(max_trips=sample, seed=seed, progress=throttled("Boltzmann"))),
            ("max-margin", MaxMarginPlanning(max_trips=sample, seed=seed, progress=throttled("max-margin"))),
            ("maxent", population),
            ("maxent-features", features_only),
            ("maxent-user", per_user_model),
        ]
        latent: list[tuple[str, WeightsPredictor]] = []  # types and attributes: their destinations too
        if "maxent-types" in chosen:
            types_say = throttled("MaxEnt (types)")
            types_model = MaxEntTypes(
                seed=config.seed, fit_many=fits_on, progress=lambda stage, _: types_say(stage), population=population
            )
            latent.append(("maxent-types", types_model))
        if "maxent-attributes" in chosen:
            known = {t.user: t.attributes for t in trips if t.attributes}
            columns = sorted({name for a in known.values() for name in a})
            if not columns:
                raise EvaluationError(
                    "maxent-attributes needs drivers with attributes (planted: --population attributes)"
                )
            attributes_say = throttled("MaxEnt (attributes)")
            attributes_model = MaxEntAttributes(
                known, columns, seed=config.seed, fit_many=fits_on, population=population,
                progress=lambda stage, _: attributes_say(stage),
            )  # fmt: skip
            latent.append(("maxent-attributes", attributes_model))
        candidates += latent
        routes = [model for key, model in candidates if key in chosen or key == "fastest"]
        oracle = None
        if truth is not None:
            oracle = WeightsPredictor("Oracle (true weights)", lambda user, group: truth[user])
            routes.append(oracle)
        if on_progress is not None:  # split, fit + score per route model, the signal, (at most 9) destinations
            steps["total"] = steps["done"] + 2 * len(routes) + 1 + 9 + 1
        for model in routes:
            say(f"fitting {model.name}")
            timed(model.name, partial(model.fit, graph, train))
            say(f"scoring {model.name} on {len(test):,} trips")
            result.routes.append(timed(model.name, partial(score_routes, graph, model, test)))
        if config.signal_min_trips and "maxent" in chosen and population.graph_ is not None:
            assert population.theta_ is not None
            say(f"per-driver signal: drivers with ≥ {config.signal_min_trips} training trips")
            found = timed(
                "per-driver signal",
                partial(
                    driver_signal, population.graph_, population.theta_, train, test, fits_on(population.graph_),
                    min_trips=config.signal_min_trips, max_drivers=config.signal_drivers, seed=config.seed,
                    train_starts=np.array([trips[i].start for i in train_index]),
                    test_starts=np.array([trips[i].start for i in test_index]), timezone=config.timezone, say=say,
                ),
            )  # fmt: skip
            if found is not None:
                result.signal, result.fitted["driver_signal"] = found
                say("per-driver signal: drop-off habits in the destination prior")
                result.dropoffs = timed(
                    "per-driver signal",
                    partial(dropoff_signal, graph.network, train, test, result.signal.users, seed=config.seed),
                )
    result.fitted["population_theta"] = dict(
        zip(graph.feature_names, map(float, population.theta_ if population.theta_ is not None else []), strict=False)
    )
    residuals = None if population.graph_ is None else population.graph_.segment_rewards
    if residuals is not None:
        result.fitted["segment_residuals"] = {
            "segments": int(residuals.shape[0]),
            "above_0.1": int((np.abs(residuals) > 0.1).sum()),
            "max_abs": float(np.abs(residuals).max()),
        }
    if per_user_model.weights_ is not None:
        result.fitted["user_strength"] = per_user_model.weights_.user_strength
        result.fitted["group_strength"] = per_user_model.weights_.group_strength

    index = SegmentIndex(graph.network)
    destination_candidates: list[tuple[str, DestinationPredictor]] = [
        ("trivial", CurrentPosition()),
        ("trivial", DeadReckoning()),
        ("markov", MarkovDestinations(1)),
        ("markov", MarkovDestinations(2)),
        ("predestination", Predestination(cell_m=config.predestination_cell_m)),
        ("maxent", MaxEntDestinations(population)),
        ("maxent-features", MaxEntDestinations(features_only)),
        ("maxent-user", MaxEntDestinations(per_user_model)),
    ]
    destination_candidates += [(key, MaxEntDestinations(model)) for key, model in latent if key in chosen]
    destinations = [model for key, model in destination_candidates if key in chosen or key == "trivial"]
    if oracle is not None:
        destinations.append(MaxEntDestinations(oracle))
    if on_progress is not None:  # now known: one step per destination model, and the durations
        steps["total"] = steps["done"] + len(destinations) + 1
    for destination_model in destinations:
        name = f"{destination_model.name} (destinations)"
        say(f"fitting and scoring {name}")
        timed(name, partial(destination_model.fit, graph, train))
        scoring = partial(score_destinations, graph, index, destination_model, test, fractions=config.fractions)
        result.destinations.append(timed(name, scoring))
    # Trip durations take their destinations from the population model (features only if that is all that ran).
    timing_model: MaxEntPopulation | None = (
        population if "maxent" in chosen else features_only if "maxent-features" in chosen else None
    )
    if timing_model is not None and any(trips[i].times is not None for i in test_index):
        say(f"fitting travel times and scoring trip durations (destinations: {timing_model.name})")
        result.durations, result.fitted["travel_times"] = timed(
            "trip durations",
            partial(score_durations, graph, trips, train_index, test_index, timing_model, config),
        )
        result.fitted["travel_times"]["destinations_from"] = timing_model.name
    return result


def score_durations(
    graph: TurnGraph,
    trips: Sequence[EvaluationTrip],
    train_index: NDArray[np.int64],
    test_index: NDArray[np.int64],
    population: MaxEntPopulation,
    config: EvaluationConfig,
) -> tuple[dict[float, DurationScores], dict[str, Any]]:
    """Learn travel times from the timed training trips; score the timed test trips' total time from each of
    ``config.duration_fractions`` of it (``models.timing.scoring``), destinations from the population model."""
    network = graph.network
    train = [trips[i] for i in train_index if trips[i].traversals is not None]
    traversals = Traversals.concatenate([t.traversals for t in train if t.traversals is not None])
    if traversals.n == 0:
        return {}, {}
    bands = TimeBands(config.timezone)
    model = fit_travel_times(network, traversals, bands, rng=np.random.default_rng(config.seed))
    totals = np.array([t.times[-1] - t.times[0] for t in train if t.times is not None and t.times[-1] > t.times[0]])
    destinations = MaxEntDestinations(population)
    posted = travel_time_s(network)

    def predictions(index: Iterable[int], fraction: float) -> list[tuple[DurationCase, CasePrediction]]:
        out = []
        for i in index:
            trip = trips[i]
            if trip.times is None or trip.positions is None:
                continue
            case = cut_trip(trip.path, network.length_m, trip.times, trip.positions, fraction)
            if case is None:
                continue
            posterior = destinations.for_trip(int(case.prefix[0]), trip.user, trip.group).posterior(case.prefix)
            planner = population.planner_for(trip.user, trip.group)
            out.append((case, predict_case(case, posterior, planner, model, posted, network.length_m, totals)))
        return out

    # Calibration cases: the newest timed training trips (up to CALIBRATION_TRIPS), cut the same way.
    timed_train = [i for i in train_index if trips[i].times is not None]
    calibration_index = sorted(timed_train, key=lambda i: trips[i].start)[-CALIBRATION_TRIPS:]
    out: dict[float, DurationScores] = {}
    calibrations = {}
    for fraction in config.duration_fractions:
        seen = predictions(calibration_index, fraction)
        calibration = Calibration.fit([p for _, p in seen], np.array([c.total_s - c.elapsed_s for c, _ in seen]))
        calibrations[f"{fraction:g}"] = {
            "shift": round(calibration.shift, 3),
            "widen": round(calibration.widen, 3),
            "point_shift": round(calibration.point_shift, 3),
        }
        scores = DurationScores()
        for case, prediction in predictions(test_index, fraction):
            record(scores, case, prediction, calibration)
        out[fraction] = scores
    fitted = {
        "training_traversals": traversals.n,
        "segments_seen": int((model.profile.traversals > 0).sum()),
        "trip_pace_tau2": round(model.moments.tau2, 4),
        "timezone": config.timezone,
        "calibration": calibrations,
    }
    return out, fitted


def _periods(
    trips: Sequence[EvaluationTrip], train_index: NDArray[np.int64], test_index: NDArray[np.int64]
) -> dict[str, float | None]:
    """First and last start time (epoch s) of the training and the test trips, and the gap between the last
    training trip and the first test trip (None where trips have no times)."""

    def span(index: NDArray[np.int64]) -> tuple[float | None, float | None]:
        starts = np.array([trips[i].start for i in index], dtype=np.float64)
        starts = starts[np.isfinite(starts)]
        return (float(starts.min()), float(starts.max())) if starts.size else (None, None)

    train_first, train_last = span(train_index)
    test_first, test_last = span(test_index)
    gap = None if train_last is None or test_first is None else test_first - train_last
    return {
        "train_first": train_first,
        "train_last": train_last,
        "test_first": test_first,
        "test_last": test_last,
        "gap_s": gap,
    }


# ---- the report ------------------------------------------------------------------------------------------


def _clean(value: Any) -> Any:
    """JSON without NaN: NaN and ±inf become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def metrics_of(evaluation: Evaluation) -> dict[str, Any]:
    """The numbers of the report, JSON-ready."""
    frequent = evaluation.frequent
    data: dict[str, Any] = {
        "meta": evaluation.meta,
        "routes": {s.name: {**s.summary(), "no_route": s.no_route} for s in evaluation.routes},
        "destinations": {s.name: s.summary() for s in evaluation.destinations},
        "seconds": {name: round(v, 2) for name, v in evaluation.seconds.items()},
        "fitted": evaluation.fitted,
    }
    if frequent is not None and frequent.any():
        data["routes_frequent_users"] = {s.name: s.summary(frequent) for s in evaluation.routes}
    if evaluation.signal is not None:
        data["driver_signal"] = signal_metrics(evaluation.signal, evaluation.dropoffs)
    if evaluation.durations:
        data["durations"] = {
            f"{fraction:g}": {
                "trips": len(scores.total_s),
                "rmsle": {name: round(scores.rmsle(name), 4) for name in DURATION_METHODS} if scores.total_s else {},
                "remaining_interval_10_90_coverage": round(scores.coverage(), 3) if scores.total_s else None,
            }
            for fraction, scores in evaluation.durations.items()
        }
    return _clean(data)


def _percent(value: float | None) -> str:
    return "–" if value is None else f"{100 * value:.2f}%"


def _number(value: float | None, digits: int = 2) -> str:
    return "N/A" if value is None else f"{value:.{digits}f}"


TRIVIAL_ROUTES = ("Fastest (free-flow time)",)
TRIVIAL_DESTINATIONS = ("Current position (trivial)", "Dead reckoning (trivial)")


def _bold(text: str, loses: bool) -> str:
    return f"**{text}**" if loses else text


def _route_table(rows: dict[str, dict[str, Any]], names: Iterable[str], first: str) -> list[str]:
    """Rows of the route tables; a model's match or ≥ 90 % share in bold where the trivial answer (the
    fastest route) does better."""
    trivial = [rows[name] for name in TRIVIAL_ROUTES if name in rows]
    best = {
        key: max((row[key] for row in trivial if row[key] is not None), default=None)
        for key in ("matching", "match_90")
    }

    def loses(name: str, key: str) -> bool:
        value = rows[name][key]
        return name not in TRIVIAL_ROUTES and value is not None and best[key] is not None and value < best[key]

    lines = [f"| {first} | Matching | 90% Match | Log Prob | Turn accuracy |", "|---|---:|---:|---:|---:|"]
    for name in names:
        row = rows[name]
        lines.append(
            f"| {name} | {_bold(_percent(row['matching']), loses(name, 'matching'))} | "
            f"{_bold(_percent(row['match_90']), loses(name, 'match_90'))} | "
            f"{_number(row['log_probability'])} | {_percent(row['turn_accuracy'])} |"
        )
    return lines


def _destination_table(rows: dict[str, dict[str, Any]], key: str, lower_is_better: bool, digits: int) -> list[str]:
    """One destination table (a row per model, a column per trip fraction); a model's value in bold where a
    trivial answer does better at that fraction."""
    trivial = [rows[name][key] for name in TRIVIAL_DESTINATIONS if name in rows]
    lines = []
    for name, row in rows.items():
        cells = []
        for c, value in enumerate(row[key]):
            others = [t[c] for t in trivial if t[c] is not None]
            if value is None or not others or name in TRIVIAL_DESTINATIONS:
                loses = False
            else:
                loses = value > min(others) if lower_is_better else value < max(others)
            text = _number(value, digits) if lower_is_better else _percent(value)
            cells.append(_bold(text, loses))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def _period_line(meta: dict[str, Any]) -> str:
    periods = meta.get("periods") or {}
    if periods.get("gap_s") is None:
        return "- Trip times: not known"

    def when(t: float) -> str:
        return time.strftime("%Y-%m-%d %H:%M", time.gmtime(t))

    return (
        f"- Training trips start {when(periods['train_first'])} – {when(periods['train_last'])} UTC, test trips "
        f"{when(periods['test_first'])} – {when(periods['test_last'])} UTC: the first test trip starts "
        f"{periods['gap_s'] / 60:.1f} min after the last training trip"
    )


def report_markdown(data: dict[str, Any]) -> str:
    """``report.md``: the seed's tables, filled in."""
    meta = data["meta"]
    routes = data["routes"]
    markov = [name for name in routes if name.startswith("Markov-")]
    others = [name for name in routes if name not in markov]
    maxent = [name for name in others if name.startswith("MaxEnt") or name.startswith("Oracle")]
    lines = [
        f"# procab evaluation — {meta.get('source', 'trips')}",
        "",
        f"- Network: {meta['network']['segments']:,} segments, {meta['network']['turns']:,} turns"
        + (f" ({meta['network_name']})" if meta.get("network_name") else ""),
        f"- Split: **{meta['config']['split']}**, seed {meta['config']['seed']}: {meta['train_trips']:,} training "
        f"trips ({meta['train_users']:,} drivers), {meta['test_trips']:,} test trips ({meta['test_users']:,} drivers)",
        _period_line(meta),
        f"- Written by `{meta.get('command', 'procab evaluate')}`",
        "- **Bold**: a model that does worse than a trivial answer (the fastest route; the current position or "
        "dead reckoning for destinations) on that measure.",
        "",
        "## Table 2 — route prediction",
        "",
        "Matching: the share of the true path's length the predicted route covers (mean over test trips). "
        "90% Match: the share of test trips matched at least 90 %. Log Prob: mean log-probability of the true "
        "path (probabilistic models). Turn accuracy: the most likely next segment at every junction of the true "
        "path with a choice, given the path so far and the destination.",
        "",
        *_route_table(routes, others, "Model"),
        "",
        "## Table 3 — Markov models by destination grid, travel time and MaxEnt",
        "",
        "Markov-k (N×N): next segment given the last k segments and the destination's cell in an N×N grid over "
        "the map (1×1 = no destination).",
        "",
        *_route_table(routes, [*markov, others[0], *maxent], "Model"),
        "",
    ]
    if "routes_frequent_users" in data:
        frequent = data["routes_frequent_users"]
        chosen = [name for name in frequent if name.startswith(("MaxEnt", "Oracle", "Fastest"))]
        count = next(iter(frequent.values()))["trips"]
        lines += [
            f"## Drivers with ≥ {meta['config']['frequent_user_trips']} training trips ({count:,} test trips)",
            "",
            *_route_table(frequent, chosen, "Model"),
            "",
        ]
    if "driver_signal" in data:
        lines += signal_report(data["driver_signal"], meta["config"]["signal_min_trips"])
    destinations = data["destinations"]
    fractions = meta["config"]["fractions"]
    header = "| Model | " + " | ".join(f"{round(100 * f)}%" for f in fractions) + " |"
    rule = "|---|" + "---:|" * len(fractions)
    tables = (
        ("top1_km", "Destination prediction error (km, top-1 place)", True, 2),
        ("point_km", "Destination prediction error (km, best single point: the posterior's geometric median)", True, 2),
        ("expected_km", "Destination prediction error (km, probability-weighted)", True, 2),
        ("top1_within_0.5km", "Share of trips whose top-1 place is within 0.5 km of the true end", False, 2),
        ("top1_within_1km", "Share of trips whose top-1 place is within 1 km of the true end", False, 2),
    )
    for key, title, lower_is_better, digits in tables:
        lines += [
            f"## {title}, against the share of the trip seen",
            "",
            header,
            rule,
            *_destination_table(destinations, key, lower_is_better, digits),
            "",
        ]
    durations = data.get("durations") or {}
    if durations:
        shares = list(durations)
        lines += [
            "## Trip duration from part of the trip (RMSLE of the total time; lower is better)",
            "",
            "Each timed test trip cut at a share of its time; every method predicts its total time (ECML/PKDD 2015's "
            "second task). Trivial rows: the training trips' times, elapsed × distance ratio, posted speeds.",
            "",
            "| Method | " + " | ".join(f"{round(100 * float(f))}%" for f in shares) + " |",
            "|---|" + "---:|" * len(shares),
        ]
        for name in DURATION_METHODS:
            values = [durations[f]["rmsle"].get(name) for f in shares]
            best = [min(durations[f]["rmsle"].values()) for f in shares]
            cells = [
                "–" if v is None else (f"**{v:.3f}**" if v == b else f"{v:.3f}")
                for v, b in zip(values, best, strict=True)
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines += [
            "| trips | " + " | ".join(str(durations[f]["trips"]) for f in shares) + " |",
            "| procab's 10–90 % interval of the remaining time: coverage | "
            + " | ".join(_percent(durations[f]["remaining_interval_10_90_coverage"]) for f in shares)
            + " |",
            "",
        ]
    lines += [
        "![destination error](destination_error.png)",
        "",
        "![route match](route_match.png)",
        "",
        "## Time per model (fit and score, seconds)",
        "",
        "| Model | Seconds |",
        "|---|---:|",
        *(f"| {name} | {seconds:.1f} |" for name, seconds in data["seconds"].items()),
        "",
    ]
    return "\n".join(lines)


def write_plots(evaluation: Evaluation, out: Path) -> list[Path]:
    """``destination_error.png`` (error against trip fraction, per model) and ``route_match.png`` (the
    distribution of route match per model, as the share of trips matched at least x)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for destination in evaluation.destinations:
        fractions = 100 * np.array(destination.fractions)
        axes[0].plot(fractions, destination.top1_km.mean(axis=0), marker="o", label=destination.name)
        axes[1].plot(fractions, destination.expected_km.mean(axis=0), marker="o", label=destination.name)
    for axis, title in zip(axes, ("top-1 place", "probability-weighted"), strict=True):
        axis.set_title(f"Destination error ({title})")
        axis.set_xlabel("share of the trip seen (%)")
        axis.grid(alpha=0.3)
    axes[0].set_ylabel("error (km)")
    axes[1].legend(fontsize=8)
    figure.tight_layout()
    path = out / "destination_error.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    written.append(path)

    figure, axis = plt.subplots(figsize=(7.5, 4.5))
    thresholds = np.linspace(0.0, 1.0, 101)
    for scores in evaluation.routes:
        if scores.name.startswith("Markov-") and not scores.name.endswith(("(1x1)", "(10x10)")):
            continue  # one unconditioned and one conditioned Markov curve per order keep the plot readable
        share = [(scores.match >= x - 1e-12).mean() for x in thresholds]
        axis.plot(100 * thresholds, 100 * np.array(share), label=scores.name)
    axis.set_xlabel("route match at least (%)")
    axis.set_ylabel("test trips (%)")
    axis.set_title("Route match distribution")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    figure.tight_layout()
    path = out / "route_match.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    written.append(path)
    return written


def write_report(evaluation: Evaluation, out: Path) -> list[Path]:
    """Write ``metrics.json``, ``report.md`` and the plots into ``out`` (created); returns the files."""
    out.mkdir(parents=True, exist_ok=True)
    data = metrics_of(evaluation)
    metrics = out / "metrics.json"
    metrics.write_text(json.dumps(data, indent=2, sort_keys=False) + "\n", encoding="utf-8")
    report = out / "report.md"
    report.write_text(report_markdown(data), encoding="utf-8")
    return [report, metrics, *write_plots(evaluation, out)]
