"""Attribute features on planted drivers (seed 3.5): is a driver with no trips predicted better from
their attributes than by the population's weights — and no worse when the attributes say nothing?

``python -m benchmarks.attributes [--drivers 60] [--new 30] [--trips 15] [--segments 2000] [--seeds 0,1,2]``

The simulator gives every driver an age and a vehicle (``models.evaluation.drivers.planted_attribute_drivers``). With
relevant attributes a driver's θ is the population's plus an age effect and a vehicle effect; with irrelevant
ones, a deviation of the same size drawn without looking at them. The model learns θ_0 and the effects of the
age bands and vehicles on the crossed road features from the training drivers' trips
(``models.maxent.attributes``); new drivers, with attributes and no trips, are scored on 10 trips each by held-out
log-likelihood per trip and route match (the MAP route between each trip's ends), against the pooled θ (the
population row: what serves a driver without trips) and the driver's planted θ (the ceiling).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.common import report


def run(drivers: int, new: int, trips: int, segments: int, seeds: list[int], strength: float | None) -> None:
    from benchmarks.types import _route_match
    from models.evaluation.drivers import planted_attribute_drivers, simulate_trips
    from models.maxent.attributes import STRENGTHS, fit_attributes
    from models.maxent.graph import TurnGraph
    from models.maxent.learning import MaxEntIRL, trip_data, trip_log_likelihoods
    from models.network.features import turn_features
    from models.network.synthetic import synthetic_city

    rows: list[tuple[str, str]] = []
    gains: dict[str, list[float]] = {"relevant": [], "irrelevant": []}
    for seed in seeds:
        rng = np.random.default_rng(seed)
        network, _ = synthetic_city(segments, rng)
        graph = TurnGraph(network, turn_features(network))
        for relevant in (True, False):
            label = "relevant" if relevant else "irrelevant"
            people = planted_attribute_drivers(graph, drivers + new, rng, relevant=relevant)
            old, fresh = people[:drivers], people[drivers:]
            simulated = simulate_trips(graph, old, trips, rng)
            data = trip_data(graph, [t.segments for t in simulated])
            pooled = MaxEntIRL(l2=1.0).fit(graph, data).theta_
            started = time.perf_counter()
            fitted = fit_attributes(
                graph, data, [t.user for t in simulated], {p.user: p.attributes for p in people}, ["age", "vehicle"],
                start=pooled, rng=np.random.default_rng(seed), strengths=STRENGTHS if strength is None else (strength,),
            )  # fmt: skip
            seconds = time.perf_counter() - started
            chosen, by_strength = fitted.strength, fitted.scores
            held = simulate_trips(graph, fresh, 10, rng)
            scores: dict[str, list[float]] = {"population θ": [], "attributes": [], "planted θ": []}
            matches: dict[str, list[float]] = {name: [] for name in scores}
            for person in fresh:
                paths = [t.segments for t in held if t.user == person.user]
                test = trip_data(graph, paths)
                thetas = {
                    "population θ": pooled,
                    "attributes": fitted.theta.get(fitted.key_of.get(person.user, ""), pooled),
                    "planted θ": person.theta,
                }
                for name, theta in thetas.items():
                    scores[name].append(float(trip_log_likelihoods(graph, theta, test).mean()))
                    matches[name].append(_route_match(graph, theta, paths))
            gain = float(np.mean(scores["attributes"]) - np.mean(scores["population θ"]))
            gains[label].append(gain)
            rows.append(
                (
                    f"seed {seed}, {label} attributes: held-out LL per trip / route match",
                    "; ".join(f"{name} {np.mean(scores[name]):.3f} / {np.mean(matches[name]):.3f}" for name in scores),
                )
            )
            rows.append(
                (
                    f"seed {seed}, {label}: attributes − population LL (per-driver sd of the difference)",
                    f"{gain:+.3f} ({np.std(np.subtract(scores['attributes'], scores['population θ'])):.3f}); "
                    f"strength {chosen:g} trips (held-out drivers: "
                    f"{', '.join(f'{k:g}: {v:.3f}' for k, v in by_strength.items()) or 'given'}); "
                    f"{seconds:.1f} s, {len(fitted.theta)} combinations",
                )
            )
    for label, values in gains.items():
        rows.append((f"median LL gain over the population θ, {label}", f"{np.median(values):+.3f}"))
    report(
        f"Attribute features: {drivers} training drivers × {trips} trips, {new} new drivers without trips, "
        f"{segments:,}-segment city, effect prior "
        + ("by held-out drivers" if strength is None else f"{strength:g} trips"),
        rows,
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--drivers", type=int, default=60)
    parser.add_argument("--new", type=int, default=30)
    parser.add_argument("--trips", type=int, default=15)
    parser.add_argument("--segments", type=int, default=2000)
    parser.add_argument("--strength", type=float, default=None, help="effect prior strength in trips (default: chosen)")
    parser.add_argument("--seeds", default="0,1,2")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    run(args.drivers, args.new, args.trips, args.segments, seeds, args.strength)


if __name__ == "__main__":
    main()
