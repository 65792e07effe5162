"""The embedded demo behind ``make run``: simulated drivers on the synthetic city go into the database,
a training job learns their weights, and the active weights predict new trips (scored against fastest and
shortest routes, and the destination as each trip unfolds)."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy.orm import Session, sessionmaker

from app.auth import digest_of, new_key
from app.catalog import register_current_network
from app.db import queries
from app.db.engine import transaction
from app.db.tables import Weights
from app.io.artifacts import load_network
from app.jobs.executors import Executor
from app.jobs.training import TrainingParameters
from app.jobs.worker import train_now
from models.evaluation.drivers import POPULATION_WEIGHTS, habitual_trips, path_polyline, planted_drivers
from models.evaluation.metrics import route_match
from models.maxent.destinations import DestinationTracker, PopulationPrior, PriorChoice, SegmentIndex, places
from models.maxent.graph import TurnGraph
from models.maxent.partition import PartitionSolver
from models.network.features import travel_time_s
from models.network.geo import haversine_m
from models.network.planning import RoutePlanner, profile_turn_costs

#: simulated trips start on 2026-07-01 (epoch seconds), one every ten minutes
DEMO_EPOCH = 1_782_864_000.0


#: the demo's drivers: twice as decided as the simulator's default population, and groups far apart, so that
#: what personalisation learns shows (routes that beat fastest, destinations that narrow)
DEMO_SCALE = 2.0
DEMO_GROUP_SPREAD = 0.5
TRIPS_PER_DRIVER = 25  # stored, for training
HELD_OUT_PER_DRIVER = 5  # simulated after them, not stored: what the demo scores
#: fractions of a held-out trip after which its destination is predicted
FRACTIONS = (0.0, 0.25, 0.5, 0.75)
PLACES_APART_M = 1500.0  # a driver's places are at least this far apart (a quarter of the city's diagonal at most)
NEAR_M = 300.0  # "the true destination" is every segment within this of its end
#: the demo trains without per-segment residuals (simulated drivers have none) and over two strengths
DEMO_TRAINING = TrainingParameters(residuals=False, strengths=(8.0, 32.0))


@dataclass(frozen=True)
class DemoReport:
    trips_added: int
    users: int
    job_id: int
    training: dict[str, Any]
    population_cosine: float
    user_cosine_median: float
    held_out: int
    route_match: dict[str, float]  # mean share of each held-out route covered, by profile
    destination_probability: dict[float, float]  # mean P(within NEAR_M of the true end) by fraction driven
    destination_top3: dict[float, float]  # share of held-out trips whose end is in the top 3 places
    served_from: str
    example_user: str
    example_origin: tuple[float, float]
    example_destination: tuple[float, float]


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def _score_held_out(
    graph: TurnGraph,
    drivers: Sequence[Any],
    stored: Sequence[Any],
    held_out: Sequence[Any],
    weights_of: dict[Any, Weights],
    choice: PriorChoice,
) -> tuple[dict[str, list[float]], dict[float, list[float]], dict[float, list[bool]]]:
    """Each held-out trip's route match under the driver's served weights, fastest and shortest, and the
    destination posterior's mass near the true end and whether it is among the top 3 places as the trip
    unfolds, from the prior the server answers with (``PopulationPrior`` under the training's ``choice``)."""
    network = graph.network
    fastest = RoutePlanner(network, profile_turn_costs(network, "fastest", travel_time_s(network)))
    shortest = RoutePlanner(network, profile_turn_costs(network, "shortest", network.length_m))
    index = SegmentIndex(network)
    everyone = PopulationPrior(
        network, index, np.array([t.segments[0] for t in stored], dtype=np.int64),
        np.array([t.segments[-1] for t in stored], dtype=np.int64), choice,
    )  # fmt: skip
    matches: dict[str, list[float]] = {"personalised": [], "fastest": [], "shortest": []}
    probability: dict[float, list[float]] = {f: [] for f in FRACTIONS}
    top3: dict[float, list[bool]] = {f: [] for f in FRACTIONS}
    for driver in drivers:
        rewards = graph.rewards(np.asarray(weights_of[driver.user].theta))
        personal, solver = RoutePlanner(network, -rewards), PartitionSolver(graph.ordering, rewards)
        own = everyone.for_user(np.array([t.segments[-1] for t in stored if t.user == driver.user], dtype=np.int64))
        for trip in (t for t in held_out if t.user == driver.user):
            path = trip.segments
            origin, goal = int(path[0]), int(path[-1])
            for name, planner in (("personalised", personal), ("fastest", fastest), ("shortest", shortest)):
                matches[name].append(route_match(network.length_m, path, planner.route(origin, goal).segments))
            prior = everyone.for_trip(own, origin)
            tracker = DestinationTracker(solver, prior, origin)
            near = np.asarray(index.tree.query_ball_point(index.xy[goal], r=NEAR_M), dtype=np.int64)
            for fraction in FRACTIONS:
                at = int(path[int(fraction * (path.shape[0] - 1))])
                posterior = prior / prior.sum() if fraction == 0.0 else tracker.probability(at)
                probability[fraction].append(float(posterior[near].sum()))
                top3[fraction].append(any(goal in place.segments for place in places(index, posterior, 3)))
    return matches, probability, top3


def run_demo(
    factory: sessionmaker[Session],
    data_dir: Path,
    network_name: str,
    seed: int,
    executor: Executor,
    say: Callable[[str], None],
    on_progress: Callable[[float, str], None] | None = None,
) -> DemoReport:
    """Simulate 2 groups × 3 drivers, each going between four places of their own (``habitual_trips``),
    store 25 trips each, train, and score the next 5 of each driver with the active weights: personalised
    routes against fastest and shortest, and the destination posterior as the trip unfolds."""
    artifact = load_network(data_dir, network_name)
    network = artifact.network
    graph = TurnGraph(network, artifact.features)
    rng = np.random.default_rng(seed)
    total = TRIPS_PER_DRIVER + HELD_OUT_PER_DRIVER
    say(f"simulating 2 groups × 3 drivers × {total} trips between places of their own, from planted weights")
    base = {name: DEMO_SCALE * value for name, value in POPULATION_WEIGHTS.items() if name in graph.feature_names}
    population, _, drivers = planted_drivers(graph, 2, 3, rng, base=base, group_spread=DEMO_GROUP_SPREAD)
    # Places 1,500 m apart in the default city; a smaller one (PROCAB_DEMO_SEGMENTS) gets them closer together.
    west, south = network.node_lonlat.min(axis=0)
    east, north = network.node_lonlat.max(axis=0)
    diagonal = float(haversine_m(west, south, east, north))
    trips, _ = habitual_trips(graph, drivers, total, rng, min_distance_m=min(PLACES_APART_M, diagonal / 4))
    stored = [t for k, t in enumerate(trips) if k % total < TRIPS_PER_DRIVER]
    held_out = [t for k, t in enumerate(trips) if k % total >= TRIPS_PER_DRIVER]
    new_trips = []
    for i, trip in enumerate(stored):
        line = path_polyline(network, trip.segments)
        times = DEMO_EPOCH + 600.0 * i + 5.0 * np.arange(line.shape[0])
        new_trips.append(
            queries.NewTrip(
                user=f"driver-{trip.user}",
                external_id=f"sim-{seed}-{i}",
                source="simulated",
                points=[[float(x), float(y), float(t)] for (x, y), t in zip(line, times, strict=True)],
                segment_path=[int(s) for s in trip.segments],
                matched_share=1.0,
                breaks=0,
            )
        )
    with transaction(factory) as session:
        row = register_current_network(session, data_dir, network_name)
        network_id = row.id
        queries.upsert_users(session, rows=[(f"driver-{d.user}", str(d.group), {"planted": True}) for d in drivers])
        added, _ = queries.add_trips(session, network=row, trips=new_trips)
    say(f"stored {added} new trips; training population, group and per-driver weights")
    job_id, result = train_now(
        factory,
        data_dir=data_dir,
        network_id=network_id,
        parameters=DEMO_TRAINING,
        executor=executor,
        on_progress=on_progress,
    )

    say(f"scoring {len(held_out)} new trips of the drivers with the active weights")
    with factory() as session:
        active = queries.active_weights(session, network_id=network_id)
        served = {
            d.user: queries.weights_for_user(session, network_id=network_id, user=f"driver-{d.user}") for d in drivers
        }
        choice = queries.destination_prior_choice(session, network_id=network_id)
    user_cosines = [
        _cosine(np.asarray(active[("user", f"driver-{d.user}")].theta), d.theta)
        for d in drivers
        if ("user", f"driver-{d.user}") in active
    ]
    scores = _score_held_out(graph, drivers, stored, held_out, {u: w for u, (w, _) in served.items()}, choice)
    matches, probability, top3 = scores
    example = held_out[0].segments
    served_from = served[drivers[0].user][1]
    return DemoReport(
        trips_added=added,
        users=len(drivers),
        job_id=job_id,
        training=result,
        population_cosine=_cosine(np.asarray(active[("population", "")].theta), population),
        user_cosine_median=float(np.median(user_cosines)) if user_cosines else float("nan"),
        held_out=len(held_out),
        route_match={name: float(np.mean(values)) for name, values in matches.items()},
        destination_probability={f: float(np.mean(v)) for f, v in probability.items()},
        destination_top3={f: float(np.mean(v)) for f, v in top3.items()},
        served_from=served_from,
        example_user=f"driver-{drivers[0].user}",
        example_origin=tuple(float(v) for v in network.geometry(int(example[0]))[0]),  # type: ignore[arg-type]
        example_destination=tuple(float(v) for v in network.geometry(int(example[-1]))[-1]),  # type: ignore[arg-type]
    )


#: the demo's keys, kept in the data directory (owner-only) so that every ``make run`` prints the same ones
DEMO_KEYS_FILE = "demo-keys.json"
DEMO_KEY_NAMES = {"client": "demo client", "admin": "demo admin"}


@dataclass(frozen=True)
class DemoKeys:
    client: str  # acts for ``user``
    admin: str
    reused: bool  # the keys of an earlier run, still live


def demo_keys(factory: sessionmaker[Session], data_dir: Path, user: str) -> DemoKeys:
    """The demo's client key (for ``user``) and admin key: an earlier run's when both are still live in this
    database (``DEMO_KEYS_FILE`` in the data directory), else new ones — and every earlier demo key revoked, so
    reruns do not pile up keys nobody holds."""
    path = data_dir / DEMO_KEYS_FILE
    try:
        kept = json.loads(path.read_text())
        client, admin = str(kept["client"]), str(kept["admin"])
    except (OSError, ValueError, KeyError, TypeError):
        client = admin = ""
    with transaction(factory) as session:
        live = [queries.find_api_key(session, digest=digest_of(key)) if key else None for key in (client, admin)]
        if (
            live[0] is not None
            and live[1] is not None
            and live[0][0].role == "client"
            and live[0][1] == user
            and live[1][0].role == "admin"
        ):
            return DemoKeys(client, admin, reused=True)
        queries.revoke_keys_named(session, names=list(DEMO_KEY_NAMES.values()))
        client, _ = new_key(session, role="client", user=user, name=DEMO_KEY_NAMES["client"])
        admin, _ = new_key(session, role="admin", name=DEMO_KEY_NAMES["admin"])
    temporary = path.with_suffix(".tmp")
    with os.fdopen(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "w") as out:
        json.dump({"client": client, "admin": admin, "user": user}, out)
    os.replace(temporary, path)
    return DemoKeys(client, admin, reused=False)
