"""Latent driver types by EM on planted drivers: are the types and their weights recovered?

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
    from models.evaluation.drivers import planted_drivers, simulate_trips
    from models.evaluation.metrics import adjusted_rand_index
    from models.maxent.driver_types import PRIOR_STRENGTH, fit_types, initial_responsibilities
    from models.maxent.graph import TurnGraph
    from models.maxent.learning import MaxEntIRL, trip_data
    from models.network.features import turn_features
    from models.network.synthetic import synthetic_city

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


def _route_match(graph, theta: np.ndarray, test) -> float:
    """Mean share of each held-out path's length that the MAP route under θ between its ends covers."""
    from models.evaluation.scores import planned_route_matches
    from models.network.planning import RoutePlanner

    return float(np.mean(planned_route_matches(RoutePlanner(graph.network, -graph.rewards(theta), landmarks=0), test)))


def run_new_drivers(n_types: int, drivers: int, trips: int, segments: int, seed: int, spread: float) -> None:
    """A new driver's type from a few trips, and which weights to serve a driver from: 10 new drivers per
    type, each with 1, 2, 3 or 5 trips seen and 10 more held out; the training drivers with their ``trips``
    trips each and 5 more held out. Held-out log-likelihood per trip and route match (the MAP route between
    the held-out trip's ends) under: the pooled θ (trivial); group shrinkage (``fit_hierarchical`` over two
    demographic groups that cut across the types, the new driver's own few trips included: what procab
    served before types); the type posterior from the trips seen (a mixture of the types' θ: a likelihood,
    no single route); the most probable type's θ; the driver's own trips shrunk toward that type
    (``fit_hierarchical(user_parents=…)``, the same strength as toward a group: what training serves now);
    and shrunk toward the posterior mean of the types' θ. Plus the posterior probability of the true type."""
    from models.evaluation.drivers import planted_drivers, simulate_trips
    from models.maxent.driver_types import driver_log_likelihoods, fit_types, type_posterior
    from models.maxent.graph import TurnGraph
    from models.maxent.hierarchy import Parents, fit_hierarchical, newton_from_prior, pooled_fisher
    from models.maxent.learning import MaxEntIRL, trip_data, trip_log_likelihoods
    from models.network.features import turn_features
    from models.network.synthetic import synthetic_city

    rng = np.random.default_rng(seed)
    network, _ = synthetic_city(segments, rng)
    graph = TurnGraph(network, turn_features(network))
    _, _, people = planted_drivers(graph, n_types, drivers + 10, rng, group_spread=spread, user_spread=0.05)
    old = [p for p in people if int(str(p.user).rsplit("-u", 1)[1]) < drivers]
    new = [p for p in people if int(str(p.user).rsplit("-u", 1)[1]) >= drivers]
    simulated = simulate_trips(graph, old, trips, rng)
    old_held = simulate_trips(graph, old, 5, rng)
    index = {d.user: u for u, d in enumerate(old)}
    data = trip_data(graph, [t.segments for t in simulated])
    owner = np.array([index[t.user] for t in simulated], dtype=np.int64)
    demographic = {d.user: f"d{int(rng.integers(2))}" for d in people}  # groups that do not follow the types
    pooled = MaxEntIRL(l2=1.0).fit(graph, data).theta_
    mixture = fit_types(graph, data, owner, n_types, rng, population=pooled)
    type_keys = list(range(mixture.n_types))
    type_theta = dict(zip(type_keys, mixture.theta, strict=True))
    fishers = {
        k: pooled_fisher(graph, data.subset(np.nonzero(mixture.labels[owner] == k)[0]), type_theta[k])
        for k in type_keys
    }
    later = simulate_trips(graph, new, 15, rng)
    rows: list[tuple[str, str]] = []
    by_driver: dict[object, list] = {}
    for trip in later:
        by_driver.setdefault(trip.user, []).append(trip)
    names = ("pooled θ", "group shrinkage", "types (posterior)", "most probable type", "own → type",
             "own → posterior mean")  # fmt: skip
    old_rows: dict[str, tuple[float, float]] = {}
    for seen in (1, 2, 3, 5):
        observed = [t for d in new for t in by_driver[d.user][:seen]]
        held = [t for d in new for t in by_driver[d.user][5:15]]  # the same 10 for every count seen
        users = [t.user for t in simulated] + [t.user for t in observed]
        all_data = trip_data(graph, [t.segments for t in simulated] + [t.segments for t in observed])
        # Every driver's type posterior from the trips seen (the training drivers' from EM).
        new_index = {d.user: u for u, d in enumerate(new)}
        new_owner = np.array([new_index[t.user] for t in observed], dtype=np.int64)
        new_data = trip_data(graph, [t.segments for t in observed])
        posterior_new, _ = type_posterior(
            driver_log_likelihoods(graph, mixture.theta, new_data, new_owner, len(new)), mixture.log_weights
        )
        most_probable = {d.user: int(posterior_new[new_index[d.user]].argmax()) for d in new}
        most_probable.update({d.user: int(mixture.labels[index[d.user]]) for d in old})
        common = dict(rng=np.random.default_rng(seed), population=pooled)
        hierarchy = fit_hierarchical(graph, all_data, users, [demographic[u] for u in users], **common)
        typed = fit_hierarchical(
            graph, all_data, users, [demographic[u] for u in users], **common,
            user_parents=Parents(most_probable, type_theta),
        )  # fmt: skip
        scores: dict[str, list[float]] = {name: [] for name in names}
        matches: dict[str, list[float]] = {name: [] for name in names if name != "types (posterior)"}
        truth_probability, hits = [], []
        for driver in new:
            u = new_index[driver.user]
            mine = trip_data(graph, [t.segments for t in observed if t.user == driver.user])
            test_paths = [t.segments for t in held if t.user == driver.user]
            test = trip_data(graph, test_paths)
            posterior = posterior_new[u]
            k = most_probable[driver.user]
            mean_theta = posterior @ mixture.theta
            thetas = {
                "pooled θ": pooled,
                "group shrinkage": hierarchy.theta_for(driver.user, demographic[driver.user]),
                "most probable type": type_theta[k],
                "own → type": typed.theta_for(driver.user),
                "own → posterior mean": newton_from_prior(
                    graph, mine, mean_theta, hierarchy.user_strength, fisher=fishers[k]
                ),
            }
            for name, theta in thetas.items():
                scores[name].append(float(trip_log_likelihoods(graph, theta, test).mean()))
                matches[name].append(_route_match(graph, theta, test_paths))
            per_type = np.array([trip_log_likelihoods(graph, th, test) for th in mixture.theta])  # (K, t)
            weighted = np.log(np.maximum(posterior, 1e-300))[:, None] + per_type
            scores["types (posterior)"].append(float(np.logaddexp.reduce(weighted, axis=0).mean()))
            true_k = np.bincount(
                mixture.labels[[index[d.user] for d in old if d.group == driver.group]], minlength=mixture.n_types
            ).argmax()
            truth_probability.append(float(posterior[true_k]))
            hits.append(bool(k == true_k))
        plural = "s" if seen > 1 else ""
        rows.append(
            (
                f"{seen} trip{plural} seen: held-out LL per trip",
                "; ".join(f"{name} {np.mean(values):.3f}" for name, values in scores.items()),
            )
        )
        rows.append(
            (
                f"{seen} trip{plural} seen: route match",
                "; ".join(f"{name} {np.mean(values):.3f}" for name, values in matches.items()),
            )
        )
        rows.append(
            (
                f"{seen} trip{plural} seen: the true type",
                f"posterior {np.mean(truth_probability):.3f}, most probable {np.mean(hits):.0%} of {len(new)} drivers",
            )
        )
        if seen == 1:  # the training drivers, with all their trips: shrinking toward a type must cost them nothing
            for name, fit in (("group shrinkage", hierarchy), ("own → type", typed)):
                lls, ms = [], []
                for driver in old:
                    test_paths = [t.segments for t in old_held if t.user == driver.user]
                    theta = fit.theta_for(driver.user)
                    lls.append(float(trip_log_likelihoods(graph, theta, trip_data(graph, test_paths)).mean()))
                    ms.append(_route_match(graph, theta, test_paths))
                old_rows[name] = (float(np.mean(lls)), float(np.mean(ms)))
    rows.append(
        (
            f"training drivers ({trips} trips each, 5 held out): LL / route match",
            "; ".join(f"{name} {ll:.3f} / {m:.3f}" for name, (ll, m) in old_rows.items()),
        )
    )
    report(
        f"New drivers' types from a few trips: {len(new)} new drivers ({n_types} planted types; {drivers} × "
        f"{trips} trips per type for training; groups cut across the types), seed {seed}",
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
    parser.add_argument("--new-drivers", action="store_true", help="instead: new drivers' types from a few trips")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    if args.new_drivers:
        for seed in seeds:
            run_new_drivers(args.types, args.drivers, args.trips, args.segments, seed, args.spread)
        return
    run(args.types, args.drivers, args.trips, args.segments, seeds, args.spread)


if __name__ == "__main__":
    main()
