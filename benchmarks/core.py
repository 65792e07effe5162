"""MaxEnt core figures on the Porto network and a 300k-segment synthetic city.

Measured, each with a baseline in the same run:
- Z(o→·) per origin (log partition vector from one origin) vs SuperLU factor-once-then-solve
  (``scipy.sparse.linalg.splu``) and vs ``spsolve`` per query (what the recursive-logit peer does);
- per-θ setup (our factorisation) vs ``splu`` with its own ordering;
- MAP route (A* with landmarks) vs a full single-source ``scipy.sparse.csgraph.dijkstra``;
- a personalised route (planted drivers' costs) on the population's landmarks lent and scaled, as the server
  first serves it, vs on the row's own landmarks (built once it routes often), vs no landmarks;
- a full fit on 1,000 trips (simulated from planted weights on Porto) by Fisher scoring vs L-BFGS;
- one destination-posterior update vs recomputing it with ``splu``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import dijkstra

from app.io.osm import read_osm
from benchmarks.common import median_seconds, report, shared_data
from models.evaluation.drivers import Driver, planted_drivers, simulate_trips
from models.maxent.destinations import DestinationTracker
from models.maxent.graph import TurnGraph
from models.maxent.inference import destination_log_posterior
from models.maxent.learning import MaxEntIRL, mean_log_likelihood, trip_data
from models.maxent.partition import PartitionSolver, TurnGraphOrdering
from models.network.features import turn_features
from models.network.planning import RoutePlanner
from models.network.synthetic import synthetic_city


def ms(seconds: float) -> str:
    return f"{seconds * 1000:,.2f} ms"


def planted_theta(graph: TurnGraph) -> np.ndarray:
    population, _, _ = planted_drivers(graph, 1, 1, np.random.default_rng(0))
    return population


def partition_figures(name: str, graph: TurnGraph, theta: np.ndarray, queries: int, rng: np.random.Generator) -> None:
    network = graph.network
    m = network.n_segments
    rewards = graph.rewards(theta)
    started = time.perf_counter()
    ordering = TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets)  # fresh, to time it
    ordering_s = time.perf_counter() - started
    setup, solver = median_seconds(lambda: PartitionSolver(graph.ordering, rewards), 5)
    origins = rng.integers(0, m, queries)
    solver.log_z_from(int(origins[0]))  # compile
    per_origin = []
    fallbacks = 0
    for origin in origins:
        t0 = time.perf_counter()
        values = solver.log_z_from(int(origin))
        per_origin.append(time.perf_counter() - t0)
        fallbacks += int(values.min() < np.log(1e-280))
    ours = float(np.median(per_origin))
    linear = []
    for origin in origins:
        t0 = time.perf_counter()
        solver.z_from(int(origin))
        linear.append(time.perf_counter() - t0)
    ours_linear = float(np.median(linear))

    matrix = (
        sp.identity(m, format="csc")
        - sp.csr_matrix((np.exp(rewards), network.turn_targets, network.turn_offsets), shape=(m, m))
    ).tocsc()
    splu_setup, factor = median_seconds(lambda: spla.splu(matrix), 3)
    unit = np.zeros(m)
    times, linear_times = [], []
    for origin in origins[:50]:
        unit[:] = 0.0
        unit[origin] = 1.0
        t0 = time.perf_counter()
        np.log(factor.solve(unit, trans="T"))
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        factor.solve(unit, trans="T")
        linear_times.append(time.perf_counter() - t0)
    splu_solve, splu_linear = float(np.median(times)), float(np.median(linear_times))
    spsolve_times = []
    for origin in origins[:5]:
        unit[:] = 0.0
        unit[origin] = 1.0
        t0 = time.perf_counter()
        spla.spsolve(matrix.T.tocsc(), unit)
        spsolve_times.append(time.perf_counter() - t0)
    spsolve = float(np.median(spsolve_times))
    report(
        f"{name}: partition functions ({m:,} segments, {network.n_turns:,} turns)",
        [
            (f"ordering, once per network ({ordering.method})", ms(ordering_s)),
            ("per-θ setup (factorisation), median of 5", ms(setup)),
            ("baseline: splu factorisation", f"{ms(splu_setup)}  (ratio {splu_setup / setup:.1f}x)"),
            ("factor nnz (L+U)", f"{solver.factor_nnz:,}"),
            (f"log Z(o→·) per origin, median of {queries}", ms(ours)),
            ("   of which needed the log-space path", f"{fallbacks} of {queries}"),
            ("baseline: splu solve per origin, and its log", f"{ms(splu_solve)}  (ratio {splu_solve / ours:.1f}x)"),
            ("Z(o→·) per origin, linear domain (a live update's)", ms(ours_linear)),
            ("baseline: splu solve per origin", f"{ms(splu_linear)}  (ratio {splu_linear / ours_linear:.1f}x)"),
            ("baseline: spsolve per query", f"{ms(spsolve)}  (ratio {spsolve / ours:.0f}x)"),
        ],
    )


def routing_figures(name: str, graph: TurnGraph, theta: np.ndarray, queries: int, rng: np.random.Generator) -> None:
    network = graph.network
    cost = -graph.rewards(theta)
    setup, planner = median_seconds(lambda: RoutePlanner(network, cost), 1)
    pairs = rng.integers(0, network.n_segments, (queries, 2))
    planner.route(int(pairs[0, 0]), int(pairs[0, 1]))  # compile
    times = []
    for origin, goal in pairs:
        t0 = time.perf_counter()
        planner.route(int(origin), int(goal))
        times.append(time.perf_counter() - t0)
    graph_matrix = sp.csr_matrix(
        (np.maximum(cost, 1e-300), network.turn_targets, network.turn_offsets), shape=(network.n_segments,) * 2
    )
    baseline, _ = median_seconds(lambda: dijkstra(graph_matrix, indices=int(pairs[1, 0])), 5)
    ours = float(np.median(times))
    report(
        f"{name}: MAP route (A* with 12 landmarks)",
        [
            ("planner setup (landmarks), per θ", ms(setup)),
            (f"route, median of {queries} random pairs", ms(ours)),
            ("   90th percentile", ms(float(np.percentile(times, 90)))),
            ("baseline: csgraph.dijkstra one-to-all", f"{ms(baseline)}  (ratio {baseline / ours:.1f}x)"),
        ],
    )


def personal_routing_figures(name: str, graph: TurnGraph, queries: int, rng: np.random.Generator) -> None:
    """Routes on four planted drivers' costs: borrowing the population row's landmarks (scaled by α, as a row is
    first served: ``RoutePlanner.borrow_landmarks``), then on landmarks of their own (``build_landmarks``: what
    a row that routes often gets), and without any (Dijkstra) as the baseline. Percentiles over all drivers."""
    network = graph.network
    population, _, drivers = planted_drivers(graph, 2, 4, np.random.default_rng(3))
    lender = RoutePlanner(network, -graph.rewards(population))
    pairs = rng.integers(0, network.n_segments, (queries, 2))
    times: dict[str, list[float]] = {"none": [], "lent": [], "own": []}
    alphas, builds = [], []
    for driver in drivers:
        cost = -graph.rewards(driver.theta)
        planners = {"none": RoutePlanner(network, cost, landmarks=0), "lent": RoutePlanner(network, cost, landmarks=0)}
        alphas.append(planners["lent"].borrow_landmarks(lender))
        own = RoutePlanner(network, cost, landmarks=0)
        own.borrow_landmarks(lender)
        started = time.perf_counter()
        own.build_landmarks(12)
        builds.append(time.perf_counter() - started)
        planners["own"] = own
        for which, planner in planners.items():
            planner.route(int(pairs[0, 0]), int(pairs[0, 1]))  # compiled
            for origin, goal in pairs:
                t0 = time.perf_counter()
                planner.route(int(origin), int(goal))
                times[which].append(time.perf_counter() - t0)

    def spread(values: list[float]) -> str:
        return f"p50 {ms(float(np.median(values)))} · p99 {ms(float(np.percentile(values, 99)))}"

    none99 = float(np.percentile(times["none"], 99))
    report(
        f"{name}: personalised routes, 4 planted drivers × {queries} random pairs",
        [
            (f"on the population's landmarks, lent (α {min(alphas):.2f}–{max(alphas):.2f})", spread(times["lent"])),
            ("on landmarks of their own", spread(times["own"])),
            ("   building them, per row (in the background)", ms(float(np.median(builds)))),
            ("baseline: no landmarks (Dijkstra)", spread(times["none"])),
            (
                "p99 ratio to the baseline: lent · own",
                f"{none99 / np.percentile(times['lent'], 99):.1f}x · {none99 / np.percentile(times['own'], 99):.1f}x",
            ),
        ],
    )


def learning_figures(graph: TurnGraph, theta: np.ndarray, n_trips: int, rng: np.random.Generator) -> None:
    trips = simulate_trips(graph, [Driver("u", "g", theta)], n_trips, rng, min_distance_m=1500.0)
    data = trip_data(graph, [t.segments for t in trips])
    lengths = np.array([len(t.segments) for t in trips])
    started = time.perf_counter()
    model = MaxEntIRL(l2=20.0).fit(graph, data)
    ours = time.perf_counter() - started
    started = time.perf_counter()
    baseline = MaxEntIRL(l2=20.0, method="lbfgs", max_iter=60).fit(graph, data)
    lbfgs = time.perf_counter() - started
    cosine = float(model.theta_ @ theta / np.linalg.norm(model.theta_) / np.linalg.norm(theta))
    truth = mean_log_likelihood(graph, theta, data)[0]
    report(
        f"Porto: full fit on {n_trips:,} simulated trips (median {np.median(lengths):.0f} segments)",
        [
            ("Fisher scoring", f"{ours:,.1f} s, {model.n_iter_} iterations, mean log-lik {model.log_likelihood_:.4f}"),
            ("baseline: L-BFGS, 60 iterations", f"{lbfgs:,.1f} s, mean log-lik {baseline.log_likelihood_:.4f}"),
            ("log-lik of the planted weights", f"{truth:.4f}"),
            ("cosine(fitted, planted)", f"{cosine:.4f}"),
        ],
    )


def _median_call_s(call: Callable[[int], object], arguments: np.ndarray) -> float:
    """Median seconds of ``call`` over ``arguments[1:]``, after one untimed call on ``arguments[0]``."""
    call(int(arguments[0]))
    times = []
    for argument in arguments[1:]:
        t0 = time.perf_counter()
        call(int(argument))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def destination_figures(graph: TurnGraph, theta: np.ndarray, queries: int, rng: np.random.Generator) -> None:
    network = graph.network
    m = network.n_segments
    solver = graph.solver(theta)
    prior = np.full(m, 1.0 / m)
    tracker = DestinationTracker(solver, prior, origin=0)
    currents = rng.integers(1, m, queries)
    ours = _median_call_s(tracker.update, currents)
    ours_probability = _median_call_s(tracker.probability, currents)
    rewards = graph.rewards(theta)
    matrix = (
        sp.identity(m, format="csc")
        - sp.csr_matrix((np.exp(rewards), network.turn_targets, network.turn_offsets), shape=(m, m))
    ).tocsc()
    factor = spla.splu(matrix)
    unit = np.zeros(m)
    unit[0] = 1.0
    log_origin = np.log(factor.solve(unit, trans="T"))
    base = []
    for current in currents[1:30]:
        unit[:] = 0.0
        unit[current] = 1.0
        t0 = time.perf_counter()
        destination_log_posterior(np.log(prior), log_origin, np.log(factor.solve(unit, trans="T")))
        base.append(time.perf_counter() - t0)
    baseline = float(np.median(base))
    report(
        "Porto: destination posterior update (new current segment)",
        [
            (f"update (log posterior), median of {queries - 1}", ms(ours)),
            ("baseline: same with splu solve", f"{ms(baseline)}  (ratio {baseline / ours:.1f}x)"),
            (
                "update as probabilities (a live update's)",
                f"{ms(ours_probability)}  (ratio {baseline / ours_probability:.1f}x)",
            ),
        ],
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--trips", type=int, default=1000)
    parser.add_argument("--city-segments", type=int, default=310_000)
    parser.add_argument("--skip-fit", action="store_true")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(1)
    path = shared_data("porto/porto.osm.pbf")
    if path is None:
        print("\n## Porto: skipped (../shared/data/porto/porto.osm.pbf not present)")
    else:
        network, _ = read_osm(path)
        porto = TurnGraph(network, turn_features(network))
        theta = planted_theta(porto)
        partition_figures("Porto", porto, theta, args.queries, rng)
        routing_figures("Porto", porto, theta, args.queries, rng)
        personal_routing_figures("Porto", porto, args.queries, rng)
        destination_figures(porto, theta, args.queries, rng)
        if not args.skip_fit:
            learning_figures(porto, theta, args.trips, rng)
    city_network, _ = synthetic_city(args.city_segments, np.random.default_rng(0))
    city = TurnGraph(city_network, turn_features(city_network))
    theta = planted_theta(city)
    partition_figures("300k city", city, theta, max(20, args.queries // 5), rng)
    routing_figures("300k city", city, theta, max(20, args.queries // 5), rng)


if __name__ == "__main__":
    main()
