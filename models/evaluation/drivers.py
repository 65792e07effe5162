"""Simulated drivers on a turn graph: planted weights, trips, and GPS traces of them.

Drivers belong to demographic groups; a driver's θ is the group's mean plus a personal deviation. Trips
go between sampled origin/destination segments and are drawn either from the MaxEnt model itself (walking
with the turn probabilities of seed Eq. 8) or — to test a model that is *not* MaxEnt — as the shortest path
under per-trip random noise on every segment's cost. Traces sample a trip's geometry every 1–30 s at a
plausible speed and add Gaussian noise in metres. Everything takes a ``numpy.random.Generator``.
"""

from __future__ import annotations

from collections.abc import Hashable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.errors import DivergentRewardError
from models.maxent.graph import TurnGraph
from models.maxent.margin import MARGIN, spectral_radius_bound
from models.maxent.partition import PartitionSolver
from models.network.features import free_flow_speed_kmh
from models.network.geo import EARTH_RADIUS_M, haversine_m
from models.network.planning import RoutePlanner
from models.network.roads import RoadNetwork

#: Planted population weights (per feature name): what drivers pay for time, turns and junctions.
POPULATION_WEIGHTS: dict[str, float] = {
    "constant": -0.6,
    "time_min": -1.6,
    "turn_left": -0.8,
    "turn_right": -0.35,
    "turn_sharp_left": -1.4,
    "turn_sharp_right": -1.0,
    "turn_u": -3.0,
    "signals": -0.5,
    "stop": -0.4,
    "km_motorway": 0.5,
    "km_primary": 0.3,
}
#: Features on which groups and drivers differ from the population.
VARYING = ("time_min", "turn_left", "turn_u", "signals", "km_motorway", "km_primary", "constant")


@dataclass(frozen=True)
class Driver:
    user: Hashable
    group: Hashable
    theta: NDArray[np.float64]
    attributes: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SimulatedTrip:
    user: Hashable
    group: Hashable
    segments: NDArray[np.int64]


def planted_drivers(
    graph: TurnGraph,
    n_groups: int,
    users_per_group: int,
    rng: np.random.Generator,
    *,
    group_spread: float = 0.35,
    user_spread: float = 0.2,
    base: dict[str, float] | None = None,
) -> tuple[NDArray[np.float64], dict[Hashable, NDArray[np.float64]], list[Driver]]:
    """Population θ, group θs and drivers: group = population + N(0, group_spread·|w|) on ``VARYING``
    features, driver = group + N(0, user_spread·|w|). Weights outside the convergence margin (certified
    ρ(A) > ``models.maxent.margin.MARGIN``, which includes every θ whose Z diverges) are redrawn."""
    population = graph.theta_from(base or {k: v for k, v in POPULATION_WEIGHTS.items() if k in graph.feature_names})
    varying = np.isin(np.array(graph.feature_names), VARYING)
    size = np.abs(population) * varying

    def draw(mean: NDArray[np.float64], spread: float) -> NDArray[np.float64]:
        for _ in range(100):
            candidate = mean + rng.normal(0.0, 1.0, mean.shape) * spread * size
            # Only weights in the model's family (ρ(A) within the convergence margin), so fits can recover them.
            if spectral_radius_bound(graph.network, graph.rewards(candidate), ordering=graph.ordering) <= MARGIN:
                return candidate
        raise DivergentRewardError("could not draw convergent weights; lower the spread")

    groups: dict[Hashable, NDArray[np.float64]] = {f"g{i}": draw(population, group_spread) for i in range(n_groups)}
    drivers = [
        Driver(user=f"{group}-u{j}", group=group, theta=draw(theta, user_spread))
        for group, theta in groups.items()
        for j in range(users_per_group)
    ]
    return population, groups, drivers


#: the planted drivers' vehicles (``planted_attribute_drivers``)
VEHICLES = ("car", "van", "moto")


def planted_attribute_drivers(
    graph: TurnGraph,
    n_drivers: int,
    rng: np.random.Generator,
    *,
    relevant: bool = True,
    spread: float = 0.6,
    user_spread: float = 0.05,
    prefix: str = "a",
) -> list[Driver]:
    """Drivers with an ``age`` (uniform 18–80) and a ``vehicle`` (``VEHICLES``). With ``relevant``, θ =
    population + (age − 49)/18 · a + b_vehicle + a little of their own (``user_spread``·|w|), where a and every
    b are drawn once per call as N(0, spread·|w|) on the ``VARYING`` features (draw training and new drivers
    in one call: they share the effects): the attributes drive preferences. Without, each driver's θ moves by
    a deviation of the same size drawn independently of their attributes (the attributes say nothing).
    All in the group "default"; weights outside the convergence margin are redrawn."""
    population = graph.theta_from({k: v for k, v in POPULATION_WEIGHTS.items() if k in graph.feature_names})
    size = np.abs(population) * np.isin(np.array(graph.feature_names), VARYING)
    age_effect = rng.normal(0.0, 1.0, population.shape) * spread * size
    vehicle_effect = {v: rng.normal(0.0, 1.0, population.shape) * spread * size for v in VEHICLES}
    drivers = []
    for j in range(n_drivers):
        for _ in range(100):
            age = float(rng.uniform(18.0, 80.0))
            vehicle = str(rng.choice(VEHICLES))
            if relevant:
                mean = population + (age - 49.0) / 18.0 * age_effect + vehicle_effect[vehicle]
            else:
                mean = population + rng.normal(0.0, 1.0, population.shape) * spread * size * np.sqrt(2.0)
            theta = mean + rng.normal(0.0, 1.0, population.shape) * user_spread * size
            if spectral_radius_bound(graph.network, graph.rewards(theta), ordering=graph.ordering) <= MARGIN:
                break
        else:
            raise DivergentRewardError("could not draw convergent weights; lower the spread")
        drivers.append(Driver(f"{prefix}{j}", "default", theta, {"age": round(age), "vehicle": vehicle}))
    return drivers


def sample_od_pairs(
    network: RoadNetwork, n: int, rng: np.random.Generator, *, min_distance_m: float = 800.0
) -> NDArray[np.int64]:
    """(n, 2) origin and destination segments at least ``min_distance_m`` apart (great circle)."""
    end = network.node_lonlat[network.segment_end_node]
    pairs = np.empty((n, 2), dtype=np.int64)
    filled = 0
    for _ in range(1000):
        candidates = rng.integers(0, network.n_segments, size=(2 * n, 2))
        a, b = end[candidates[:, 0]], end[candidates[:, 1]]
        far = haversine_m(a[:, 0], a[:, 1], b[:, 0], b[:, 1]) >= min_distance_m
        take = candidates[far][: n - filled]
        pairs[filled : filled + take.shape[0]] = take
        filled += take.shape[0]
        if filled == n:
            return pairs
    raise ValueError(f"the network has too few segment pairs {min_distance_m:.0f} m apart")


def sample_maxent_path(
    graph: TurnGraph,
    solver: PartitionSolver,
    rewards: NDArray[np.float64],
    origin: int,
    goal: int,
    rng: np.random.Generator,
    *,
    max_steps: int = 100_000,
) -> NDArray[np.int64]:
    """A path o→g drawn from P(ζ | o, g) ∝ exp(θ·f_ζ): turns by seed Eq. 8, stopping at g with
    probability 1 / Z(g→g)."""
    network = graph.network
    log_z_to = solver.log_z_to(goal)
    path = [origin]
    at = origin
    for _ in range(max_steps):
        if at == goal and rng.random() < np.exp(-log_z_to[goal]):
            return np.array(path, dtype=np.int64)
        span = slice(network.turn_offsets[at], network.turn_offsets[at + 1])
        log_p = rewards[span] + log_z_to[network.turn_targets[span]] - log_z_to[at]
        p = np.exp(log_p - log_p.max())
        choice = rng.choice(p.shape[0], p=p / p.sum())
        at = int(network.turn_targets[span.start + choice])
        path.append(at)
    raise RuntimeError(f"no stop within {max_steps} steps: the weights are too close to divergence")


def sample_noisy_cost_path(
    network: RoadNetwork,
    turn_cost: NDArray[np.float64],
    origin: int,
    goal: int,
    rng: np.random.Generator,
    *,
    noise: float = 0.4,
) -> NDArray[np.int64]:
    """The cheapest path o→g after multiplying every segment's cost by its own log-normal(0, noise)
    draw for this trip: a plausible, non-MaxEnt driver."""
    factor = rng.lognormal(0.0, noise, network.n_segments)
    noisy = turn_cost * factor[network.turn_targets]
    return RoutePlanner(network, noisy, landmarks=0).route(origin, goal).segments


def habitual_places(
    network: RoadNetwork, n: int, rng: np.random.Generator, *, min_distance_m: float = 1500.0
) -> NDArray[np.int64]:
    """(n,) segments, pairwise at least ``min_distance_m`` apart (great circle between their ends): the
    places one driver goes between (home, work, …). Raises ``ValueError`` when the network is too small."""
    end = network.node_lonlat[network.segment_end_node]
    chosen: list[int] = []
    for _ in range(1000 * n):
        if len(chosen) == n:
            break
        s = int(rng.integers(network.n_segments))
        if all(haversine_m(end[s, 0], end[s, 1], end[c, 0], end[c, 1]) >= min_distance_m for c in chosen):
            chosen.append(s)
    if len(chosen) < n:
        raise ValueError(f"could not place {n} segments {min_distance_m:.0f} m apart on this network")
    return np.array(chosen, dtype=np.int64)


def habitual_trips(
    graph: TurnGraph,
    drivers: list[Driver],
    trips_per_driver: int,
    rng: np.random.Generator,
    *,
    places_per_driver: int = 4,
    min_distance_m: float = 1500.0,
) -> tuple[list[SimulatedTrip], dict[Hashable, NDArray[np.int64]]]:
    """Trips of drivers who go between a few places of their own: each driver's ``habitual_places``, and a
    day of chained trips — each starts where the previous one ended and goes to another of the driver's
    places, chosen at random, along a MaxEnt path of the driver's weights (seed Eq. 6). Returns the trips
    (driver by driver, in order) and every driver's places."""
    trips: list[SimulatedTrip] = []
    places: dict[Hashable, NDArray[np.int64]] = {}
    for driver in drivers:
        own = habitual_places(graph.network, places_per_driver, rng, min_distance_m=min_distance_m)
        places[driver.user] = own
        rewards = graph.rewards(driver.theta)
        solver = PartitionSolver(graph.ordering, rewards)
        at = int(rng.integers(places_per_driver))
        for _ in range(trips_per_driver):
            to = int(rng.choice([k for k in range(places_per_driver) if k != at]))
            path = sample_maxent_path(graph, solver, rewards, int(own[at]), int(own[to]), rng)
            trips.append(SimulatedTrip(driver.user, driver.group, path))
            at = to
    return trips, places


def simulate_trips(
    graph: TurnGraph,
    drivers: list[Driver],
    trips_per_driver: int,
    rng: np.random.Generator,
    *,
    generator: str = "maxent",
    min_distance_m: float = 800.0,
) -> list[SimulatedTrip]:
    """``trips_per_driver`` trips for each driver, from the MaxEnt model (``generator="maxent"``) or as
    noisy-cost shortest paths (``"noisy_cost"``, costs −θ·f clipped at a small positive floor)."""
    if generator not in ("maxent", "noisy_cost"):
        raise ValueError("generator must be 'maxent' or 'noisy_cost'")
    trips = []
    for driver in drivers:
        rewards = graph.rewards(driver.theta)
        pairs = sample_od_pairs(graph.network, trips_per_driver, rng, min_distance_m=min_distance_m)
        if generator == "maxent":
            solver = PartitionSolver(graph.ordering, rewards)
            paths = [sample_maxent_path(graph, solver, rewards, int(o), int(g), rng) for o, g in pairs]
        else:
            cost = np.maximum(-rewards, 1e-3)
            paths = [sample_noisy_cost_path(graph.network, cost, int(o), int(g), rng) for o, g in pairs]
        trips += [SimulatedTrip(driver.user, driver.group, path) for path in paths]
    return trips


def path_polyline(network: RoadNetwork, segments: NDArray[np.int64]) -> NDArray[np.float64]:
    """(p, 2) the geometry of a segment path as one polyline (shared junction points once)."""
    return network.path_points(segments)


def render_gps(
    network: RoadNetwork,
    segments: NDArray[np.int64],
    rng: np.random.Generator,
    *,
    sigma_m: float = 10.0,
    interval_s: float | None = None,
    start_time: float = 0.0,
) -> NDArray[np.float64]:
    """(n, 3) GPS points [lon, lat, t] of a drive along ``segments``: sampled every ``interval_s`` seconds
    (default: drawn in [1, 30] per trace) at 60–100 % of free-flow speed, with N(0, σ) noise per axis."""
    interval = float(rng.uniform(1.0, 30.0)) if interval_s is None else float(interval_s)
    if interval <= 0:
        raise ValueError("interval_s must be positive")
    line = path_polyline(network, segments)
    step = haversine_m(line[:-1, 0], line[:-1, 1], line[1:, 0], line[1:, 1])
    distance = np.concatenate([[0.0], np.cumsum(step)])
    # Time along the line: each segment's points at its speed, varied per trip.
    speeds = free_flow_speed_kmh(network)[segments] / 3.6 * rng.uniform(0.6, 1.0)
    counts = np.array([network.geometry(int(s)).shape[0] - 1 for s in segments])
    speed_per_step = np.repeat(speeds, counts)
    elapsed = np.concatenate([[0.0], np.cumsum(step / speed_per_step)])
    times = np.arange(0.0, elapsed[-1] + 1e-9, interval)
    if times[-1] < elapsed[-1]:
        times = np.append(times, elapsed[-1])  # the trace ends where the trip does
    along = np.interp(times, elapsed, distance)
    lon = np.interp(along, distance, line[:, 0])
    lat = np.interp(along, distance, line[:, 1])
    noise = rng.normal(0.0, sigma_m, (times.shape[0], 2))
    lat_noisy = lat + np.degrees(noise[:, 1] / EARTH_RADIUS_M)
    lon_noisy = lon + np.degrees(noise[:, 0] / (EARTH_RADIUS_M * np.cos(np.radians(lat))))
    return np.stack([lon_noisy, lat_noisy, start_time + times], axis=1)
