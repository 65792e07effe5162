"""Does time-of-day context, or learned travel times, improve the route model on real trips?

``python -m benchmarks.context [--timezone Europe/Lisbon]``

On the shared Porto trips, split by time (the newest 20 % held out), every model's held-out log-likelihood
per trip, log P(path | origin, destination), against the population model (posted speeds in ``time_min``,
one θ for everyone, with per-segment residuals) — the paired mean difference with a 95 % bootstrap
interval over the test trips (positive: better than the population):

* **weights by time band**: θ per departure band (``models.timing.bands``) shrunk toward the population's
  (``fit_hierarchical`` with the band as the group), each trip scored with its band's θ;
* **learned travel times**: ``time_min`` from the learned speed profile (``models.timing``, fitted on the
  training trips, their all-day mean) instead of posted speeds, the population refitted on it.

A benchmark of the model, not of speed: it prints figures, and its result goes in the README.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.common import report, shared_data


def _bootstrap(difference: np.ndarray, rng: np.random.Generator, rounds: int = 2000) -> tuple[float, float]:
    means = [rng.choice(difference, difference.shape[0]).mean() for _ in range(rounds)]
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


def run(timezone: str) -> None:
    from app.evaluation import labelled, split_trips, trips_from_traces
    from app.io.osm import read_osm
    from app.io.traces import read_porto
    from models.evaluation.predictors import MaxEntPopulation
    from models.maxent.graph import TurnGraph
    from models.maxent.hierarchy import fit_hierarchical
    from models.maxent.learning import trip_data, trip_log_likelihoods
    from models.network.features import FEATURE_NAMES, TurnFeatures, turn_features
    from models.timing.bands import TimeBands
    from models.timing.model import fit_travel_times
    from models.timing.traversals import Traversals

    osm, csv = shared_data("porto/porto.osm.pbf"), shared_data("porto/trips_2013-07-01.csv")
    assert osm is not None and csv is not None, "needs ../shared/data/porto"
    started = time.perf_counter()
    network, _ = read_osm(osm)
    features = turn_features(network)
    graph = TurnGraph(network, features)
    trips, _ = trips_from_traces(network, read_porto(csv).traces)
    train_index, test_index = split_trips(trips, "time", 0)
    train, test = labelled(trips, train_index), labelled(trips, test_index)
    bands = TimeBands(timezone)
    band_of = {t.trip: bands.band(t.start) for t in trips}
    rng = np.random.default_rng(0)

    population = MaxEntPopulation()
    population.fit(graph, train)
    assert population.graph_ is not None and population.theta_ is not None
    base_graph = population.graph_
    test_data = trip_data(base_graph, test.paths)
    base = trip_log_likelihoods(base_graph, population.theta_, test_data)

    # Weights by time band, on top of the population (its residuals too).
    train_bands = [band_of[trips[i].trip] for i in train_index]
    test_bands = [band_of[trips[i].trip] for i in test_index]
    hierarchical = fit_hierarchical(
        base_graph,
        trip_data(base_graph, train.paths),
        train_bands,
        train_bands,
        strengths=(4.0, 16.0, 64.0, 256.0),
        rng=rng,
        population=population.theta_,
    )
    by_band = np.empty(len(test_index))
    for band in sorted(set(test_bands)):
        rows = np.flatnonzero(np.array(test_bands) == band)
        theta = hierarchical.theta_for(band, band)
        subset = trip_data(base_graph, [test.paths[r] for r in rows])
        by_band[rows] = trip_log_likelihoods(base_graph, theta, subset)

    # Learned travel times in the time feature.
    traversals = Traversals.concatenate([trips[i].traversals for i in train_index if trips[i].traversals is not None])
    model = fit_travel_times(network, traversals, bands, rng=rng)
    learned_minutes = np.mean([model.segment_moments(b)[0] for b in range(bands.n_bands)], axis=0) / 60.0
    values = np.array(features.values)
    values[:, FEATURE_NAMES.index("time_min")] = learned_minutes[network.turn_targets]
    learned_graph = TurnGraph(network, TurnFeatures(features.names, values))
    learned_population = MaxEntPopulation("MaxEnt (population, learned times)")
    learned_population.fit(learned_graph, train)
    assert learned_population.graph_ is not None and learned_population.theta_ is not None
    learned = trip_log_likelihoods(
        learned_population.graph_, learned_population.theta_, trip_data(learned_population.graph_, test.paths)
    )

    seen = ", ".join(f"{bands.names[b]} {test_bands.count(b)}" for b in sorted(set(test_bands)))
    rows = [("test trips (newest 20 %)", f"{len(test_index)}: {seen}")]
    rows.append(("population, mean held-out log-likelihood per trip", f"{base.mean():.3f}"))
    for name, scores in (("weights by time band", by_band), ("learned travel times in time_min", learned)):
        low, high = _bootstrap(scores - base, rng)
        rows.append((f"{name}: mean", f"{scores.mean():.3f}"))
        rows.append(("  − population (95 % bootstrap)", f"{(scores - base).mean():+.4f}  [{low:+.4f}, {high:+.4f}]"))
    rows.append(("band strengths chosen (group, user)", f"{hierarchical.group_strength}, {hierarchical.user_strength}"))
    rows.append(("seconds", f"{time.perf_counter() - started:.0f}"))
    report("Time-of-day context and learned travel times in the route model (Porto, time split)", rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--timezone", default="Europe/Lisbon")
    args = parser.parse_args(argv)
    run(args.timezone)


if __name__ == "__main__":
    main()
