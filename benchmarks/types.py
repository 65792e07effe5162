"""Latent driver types by EM on planted drivers (issue 18): are the types and their weights recovered?

``python -m benchmarks.types [--types 3] [--drivers 30] [--trips 30] [--segments 2000] [--seeds 0,1,2]``

The simulator plants K types (each the default population's θ with its varying features moved by
``--spread`` × |w|), drivers of a type carry its θ and a little of their own (0.05 × |w|), and trips are
MaxEnt samples; the labels are hidden from the fit and used only to score it. Rows, per seed and their
median: the adjusted Rand index of EM's types and of its start alone (k-means++ on the drivers' one-step
estimates: what EM adds); each type's cosine to the planted θ, for EM, for the fit told the labels (what
the trips allow at all: features that move together cap it), and for the pooled population θ (the trivial
answer: one type for all); the BIC of K = 1…K+2 asked for, with the types EM kept (a type left without
mass is dropped; the lowest BIC, fewest types on a tie, should be K); and EM's time.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from benchmarks.common import report


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def run(n_types: int, drivers: int, trips: int, segments: int, seeds: list[int], spread: float) -> None:
    from models.driver_types import PRIOR_STRENGTH, fit_types, initial_responsibilities
    from models.drivers import planted_drivers, simulate_trips
    from models.features import turn_features
    from models.graph import TurnGraph
    from models.learning import MaxEntIRL, trip_data
    from models.metrics import adjusted_rand_index
    from models.synthetic import synthetic_city

    rows: list[tuple[str, str]] = []
    summary: dict[str, list[float]] = {"ari": [], "ari_start": [], "em": [], "labelled": [], "pooled": []}
    for seed in seeds:
        rng = np.random.default_rng(seed)
        network, _ = synthetic_city(segments, rng)
        graph = TurnGraph(network, turn_features(network))
        _, planted, people = planted_drivers(graph, n_types, drivers, rng, group_spread=spread, user_spread=0.05)
        simulated = simulate_trips(graph, people, trips, rng)
        index = {d.user: u for u, d in enumerate(people)}
        data = trip_data(graph, [t.segments for t in simulated])
        owner = np.array([index[t.user] for t in simulated], dtype=np.int64)
        names = list(planted)
        truth = np.array([names.index(d.group) for d in people], dtype=np.int64)
        pooled = MaxEntIRL(l2=1.0).fit(graph, data).theta_
        start = initial_responsibilities(graph, data, owner, len(people), n_types, pooled, np.random.default_rng(seed))
        started = time.perf_counter()
        mixture = fit_types(graph, data, owner, n_types, rng, population=pooled)
        seconds = time.perf_counter() - started
        bics, kept = {}, {}
        for k in range(1, n_types + 3):
            other = (
                mixture
                if k == n_types
                else fit_types(graph, data, owner, k, np.random.default_rng(seed), population=pooled, restarts=1)
            )
            bics[k], kept[k] = other.bic, other.n_types
        ari, ari_start = adjusted_rand_index(truth, mixture.labels), adjusted_rand_index(truth, start.argmax(axis=1))
        em, labelled, trivial = [], [], []
        for k, name in enumerate(names):
            found = mixture.theta[np.bincount(mixture.labels[truth == k], minlength=mixture.n_types).argmax()]
            told = MaxEntIRL(l2=PRIOR_STRENGTH).fit(graph, data.subset(np.nonzero(truth[owner] == k)[0])).theta_
            em.append(_cosine(found, planted[name]))
            labelled.append(_cosine(told, planted[name]))
            trivial.append(_cosine(pooled, planted[name]))
        for key, value in (("ari", ari), ("ari_start", ari_start)):
            summary[key].append(value)
        for key, values in (("em", em), ("labelled", labelled), ("pooled", trivial)):
            summary[key].append(min(values))
        best_k = kept[min(bics, key=lambda k: (round(bics[k], 6), kept[k]))]
        rows += [
            (f"seed {seed}: ARI EM / its start", f"{ari:.3f} / {ari_start:.3f}"),
            (
                f"seed {seed}: cosine to planted, per type",
                f"EM {', '.join(f'{c:.3f}' for c in em)}; labelled fit {', '.join(f'{c:.3f}' for c in labelled)}; "
                f"pooled θ {', '.join(f'{c:.3f}' for c in trivial)}",
            ),
            (
                f"seed {seed}: BIC by K asked (types kept; chosen: {best_k})",
                ", ".join(f"{k} ({kept[k]}): {b:,.0f}" for k, b in bics.items()),
            ),
            (f"seed {seed}: EM time", f"{seconds:.1f} s ({mixture.n_iter} iterations, {mixture.dropped} dropped)"),
        ]
    rows += [
        ("median ARI (EM / start)", f"{np.median(summary['ari']):.3f} / {np.median(summary['ari_start']):.3f}"),
        (
            "median of the worst type's cosine",
            f"EM {np.median(summary['em']):.3f}, labelled fit {np.median(summary['labelled']):.3f}, "
            f"pooled θ {np.median(summary['pooled']):.3f}",
        ),
    ]
    report(
        f"Latent types by EM: {n_types} planted types × {drivers} drivers × {trips} trips, {segments:,}-segment "
        f"city, spread {spread}",
        rows,
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--types", type=int, default=3)
    parser.add_argument("--drivers", type=int, default=30, help="drivers per type")
    parser.add_argument("--trips", type=int, default=30, help="trips per driver")
    parser.add_argument("--segments", type=int, default=2000)
    parser.add_argument("--spread", type=float, default=1.2, help="how far types lie from the population")
    parser.add_argument("--seeds", default="0,1,2")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    run(args.types, args.drivers, args.trips, args.segments, seeds, args.spread)


if __name__ == "__main__":
    main()
