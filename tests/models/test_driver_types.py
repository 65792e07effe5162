"""Latent driver types by EM: the pieces against brute force, and planted types recovered."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from models.evaluation.drivers import planted_drivers, simulate_trips
from models.evaluation.metrics import adjusted_rand_index
from models.maxent.driver_types import PRIOR_STRENGTH, choose_types, driver_log_likelihoods, fit_types, type_posterior
from models.maxent.graph import TurnGraph
from models.maxent.learning import MaxEntIRL, TripData, trip_data, trip_log_likelihoods
from models.network.features import turn_features
from models.network.synthetic import synthetic_city


def test_adjusted_rand_index_against_pair_counting():
    """Against its definition, counted over every pair of items, on random labellings; and known values."""
    rng = np.random.default_rng(0)
    for _ in range(30):
        n = int(rng.integers(4, 12))
        a, b = rng.integers(0, 3, n), rng.integers(0, 4, n)
        pairs = list(itertools.combinations(range(n), 2))
        same_a = np.array([a[i] == a[j] for i, j in pairs])
        same_b = np.array([b[i] == b[j] for i, j in pairs])
        index = float((same_a & same_b).sum())
        expected = same_a.sum() * same_b.sum() / len(pairs)
        top = 0.5 * (same_a.sum() + same_b.sum())
        want = 1.0 if top == expected else (index - expected) / (top - expected)
        assert adjusted_rand_index(a, b) == pytest.approx(want, abs=1e-12)
    assert adjusted_rand_index(np.array([0, 0, 1, 1]), np.array([1, 1, 0, 0])) == 1.0
    assert adjusted_rand_index(np.array([0, 0, 1, 1]), np.array([0, 0, 1, 2])) == pytest.approx(4 / 7)
    assert adjusted_rand_index(np.array([0, 0, 1, 1]), np.array([0, 1, 0, 1])) == pytest.approx(-0.5)


def test_type_posterior_is_bayes_rule():
    rng = np.random.default_rng(1)
    log_likelihood, log_weights = rng.normal(-20, 5, (6, 3)), np.log(np.array([0.5, 0.3, 0.2]))
    posterior, marginal = type_posterior(log_likelihood, log_weights)
    joint = np.exp(log_likelihood) * np.exp(log_weights)
    np.testing.assert_allclose(posterior, joint / joint.sum(axis=1, keepdims=True), rtol=1e-10)
    np.testing.assert_allclose(marginal, np.log(joint.sum(axis=1)), rtol=1e-10)


@pytest.fixture(scope="module")
def typed_city():
    """3 planted types far apart, 8 drivers each (a driver = their type's θ and a little of their own),
    20 trips per driver; the labels are kept only to score the fit."""
    rng = np.random.default_rng(4)
    network, _ = synthetic_city(900, rng)
    graph = TurnGraph(network, turn_features(network))
    _, types, drivers = planted_drivers(graph, 3, 8, rng, group_spread=1.2, user_spread=0.05)
    trips = simulate_trips(graph, drivers, 20, rng, min_distance_m=600.0)
    index = {d.user: u for u, d in enumerate(drivers)}
    data = trip_data(graph, [t.segments for t in trips])
    owner = np.array([index[t.user] for t in trips], dtype=np.int64)
    truth = np.array([list(types).index(d.group) for d in drivers], dtype=np.int64)
    pooled = MaxEntIRL(l2=1.0).fit(graph, data).theta_
    return graph, data, owner, truth, np.array([types[g] for g in types]), pooled, rng


def test_driver_log_likelihoods_sum_each_drivers_trips(typed_city):
    graph, data, owner, _, planted, _, _ = typed_city
    found = driver_log_likelihoods(graph, planted, data, owner, int(owner.max()) + 1)
    for k in range(planted.shape[0]):
        per_trip = trip_log_likelihoods(graph, planted[k], data)
        np.testing.assert_allclose(found[:, k], np.bincount(owner, weights=per_trip), rtol=1e-10)


def test_em_recovers_planted_types_and_their_weights(typed_city):
    """The drivers' types up to naming (ARI), and each type's θ as the fit that knows the labels finds it:
    on this city some features move together (motorways are the roads faster than 80 km/h), so even that
    fit is only ~0.9 from the planted θ by cosine — EM must match it, not do better."""
    graph, data, owner, truth, planted, pooled, rng = typed_city
    mixture = fit_types(graph, data, owner, 3, rng, population=pooled, restarts=2)
    assert mixture.n_types == 3 and mixture.converged
    assert adjusted_rand_index(truth, mixture.labels) >= 0.9
    for k in range(3):
        fitted = mixture.theta[np.bincount(mixture.labels[truth == k], minlength=3).argmax()]
        keep = np.nonzero(truth[owner] == k)[0]
        labelled = MaxEntIRL(l2=PRIOR_STRENGTH).fit(graph, data.subset(keep)).theta_
        assert _cosine(fitted, labelled) >= 0.98, k
        assert _cosine(fitted, planted[k]) >= 0.8, k
    assert np.all(mixture.responsibilities.max(axis=1) > 0.9), "20 trips each settle a driver's type"


def _cosine(a, b):
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


def test_bic_prefers_the_planted_number_of_types(typed_city):
    graph, data, owner, _, _, pooled, rng = typed_city
    best, scores = choose_types(graph, data, owner, (1, 3), rng, population=pooled, restarts=1)
    assert best.n_types == 3 and scores[3] < scores[1]


def test_few_trip_drivers_are_served_better_from_their_type_than_from_their_group(typed_city):
    """A new driver with 2 trips, shrunk toward the type those trips make most probable
    (``fit_hierarchical(user_parents=…)``, what a training with types serves), predicts their next trips
    better than shrunk toward a demographic group that cuts across the types; and with a prior far stronger
    than their trips, a driver's weights are their type's θ exactly (the parent is really the type)."""
    from models.evaluation.drivers import Driver
    from models.maxent.hierarchy import Parents, fit_hierarchical

    graph, data, owner, _, planted, pooled, _ = typed_city
    rng = np.random.default_rng(11)
    mixture = fit_types(graph, data, owner, 3, np.random.default_rng(5), population=pooled, restarts=1)
    n_old = int(owner.max()) + 1
    new = [Driver(f"new{k}-{j}", f"g{k}", planted[k]) for k in range(3) for j in range(3)]
    later = simulate_trips(graph, new, 10, rng, min_distance_m=600.0)
    seen = [t for d in new for t in [u for u in later if u.user == d.user][:2]]
    held = [t for d in new for t in [u for u in later if u.user == d.user][2:]]
    new_index = {d.user: u for u, d in enumerate(new)}
    seen_data = trip_data(graph, [t.segments for t in seen])
    seen_owner = np.array([new_index[t.user] for t in seen], dtype=np.int64)
    posterior, _ = type_posterior(
        driver_log_likelihoods(graph, mixture.theta, seen_data, seen_owner, len(new)), mixture.log_weights
    )
    parents = {d.user: int(posterior[new_index[d.user]].argmax()) for d in new}
    users = [f"old{u}" for u in owner] + [t.user for t in seen]
    parents.update({f"old{u}": int(mixture.labels[u]) for u in range(n_old)})
    names = sorted(set(users))
    groups = [f"d{names.index(u) % 2}" for u in users]  # demographic groups that cut across the types
    combined = TripData.concat([data, trip_data(graph, [t.segments for t in seen])])
    common = dict(strengths=(4.0, 16.0), rng=np.random.default_rng(0), population=pooled)
    by_group = fit_hierarchical(graph, combined, users, groups, **common)
    by_type = fit_hierarchical(graph, combined, users, groups, **common,
                               user_parents=Parents(parents, dict(enumerate(mixture.theta))))  # fmt: skip
    score = {"group": [], "type": []}
    for d in new:
        test = trip_data(graph, [t.segments for t in held if t.user == d.user])
        score["group"].append(trip_log_likelihoods(graph, by_group.theta_for(d.user), test).mean())
        score["type"].append(trip_log_likelihoods(graph, by_type.theta_for(d.user), test).mean())
    assert np.mean(score["type"]) > np.mean(score["group"]) + 0.3, score
    assert np.mean(np.array(score["type"]) > np.array(score["group"])) >= 0.7
    rigid = fit_hierarchical(graph, combined, users, groups, **{**common, "strengths": (1e9,)},
                             user_parents=Parents(parents, dict(enumerate(mixture.theta))))  # fmt: skip
    for d in new[:3]:
        np.testing.assert_allclose(rigid.theta_for(d.user), mixture.theta[parents[d.user]], atol=1e-5)
