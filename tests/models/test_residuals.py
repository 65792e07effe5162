"""Per-segment residuals: expected entries against brute force, the gradient, and recovery of planted ones."""

import numpy as np
import pytest

from models.evaluation.drivers import Driver, planted_drivers, simulate_trips
from models.maxent.graph import TurnGraph
from models.maxent.learning import MaxEntIRL, trip_data, trip_log_likelihoods
from models.maxent.margin import MARGIN, spectral_radius_bound
from models.maxent.residuals import entry_statistics, fit_segment_rewards, fit_with_residuals
from models.network.features import turn_features
from models.network.synthetic import synthetic_city
from tests.models.brute import enumerate_paths
from tests.models.test_partition import LINKS, SQUARE
from tests.models.tiny import network_from_links


def test_expected_entries_match_enumeration_on_a_tiny_graph():
    network, _, _ = network_from_links(SQUARE, LINKS)
    graph = TurnGraph(network, turn_features(network))
    theta = graph.theta_from({"length_km": -8.0, "constant": -2.5, "turn_u": -1.0})
    delta = np.random.default_rng(5).normal(0.0, 0.3, network.n_segments)
    with_residuals = graph.with_segment_rewards(delta)
    rewards = with_residuals.rewards(theta)
    dense = graph.features.values @ theta  # the compiled sparse rewards against the plain product
    np.testing.assert_allclose(graph.rewards(theta), dense, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rewards, dense + delta[network.turn_targets], rtol=1e-12, atol=1e-12)
    pairs = [(0, 5), (2, 2), (7, 1), (3, 6)]
    # entry_statistics needs only each trip's origin, goal and weight: take any enumerated path between them.
    paths, weights = [], []
    for (origin, goal), weight in zip(pairs, (1.0, 2.0, 1.0, 0.5), strict=True):
        enumerated = enumerate_paths(network, rewards, origin, floor=1e-22)
        path = next(p for p in enumerated.paths if p[-1] == goal)
        paths.append(np.array(path))
        weights.append(weight)
    trips = trip_data(graph, paths, np.array(weights))
    log_z, expected = entry_statistics(with_residuals, with_residuals.solver(theta), trips)
    brute = np.zeros(network.n_segments)
    for (origin, goal), weight, z in zip(pairs, weights, log_z, strict=True):
        enumerated = enumerate_paths(network, rewards, origin, floor=1e-22)
        ends = [i for i, p in enumerate(enumerated.paths) if p[-1] == goal]
        total = enumerated.weights[ends].sum()
        assert z == pytest.approx(np.log(total), abs=1e-9)
        for i in ends:
            np.add.at(brute, list(enumerated.paths[i][1:]), weight * enumerated.weights[i] / total)
    np.testing.assert_allclose(expected, brute, rtol=1e-8, atol=1e-12)


@pytest.fixture(scope="module")
def planted_corridors():
    """Drivers with the planted population θ who also like some streets and avoid others (per-segment
    rewards the features cannot express), and their trips."""
    network, _ = synthetic_city(1500, np.random.default_rng(8))
    graph = TurnGraph(network, turn_features(network))
    rng = np.random.default_rng(9)
    theta, _, _ = planted_drivers(graph, 1, 1, rng)
    truth = np.zeros(network.n_segments)
    chosen = rng.choice(network.n_segments, size=network.n_segments // 5, replace=False)
    truth[chosen] = rng.choice([-1.0, 1.0], size=chosen.shape[0])
    planted = graph.with_segment_rewards(truth)
    # Keep the planted model inside the margin so the fit can reach it.
    constant = graph.feature_names.index("constant")
    bound = spectral_radius_bound(network, planted.rewards(theta))
    if bound > 0.9 * MARGIN:
        theta[constant] -= np.log(bound / (0.9 * MARGIN))
    trips = simulate_trips(planted, [Driver("u", "g", theta)], 1400, rng)
    paths = [t.segments for t in trips if t.segments.shape[0] >= 2]
    return graph, theta, truth, paths


def test_residuals_recover_planted_street_preferences_and_generalise(planted_corridors):
    graph, theta, truth, paths = planted_corridors
    train, held = trip_data(graph, paths[:1000]), trip_data(graph, paths[1000:])
    delta = fit_segment_rewards(graph, train, theta, max_iter=25)
    visited = np.asarray(train.entries.sum(axis=0)).ravel() >= 30
    assert visited.sum() > 50
    assert np.corrcoef(delta[visited], truth[visited])[0, 1] > 0.7
    # Held-out trips are likelier with the residuals than without, and the fit stayed inside the margin.
    fitted = graph.with_segment_rewards(delta)
    assert trip_log_likelihoods(fitted, theta, held).mean() > trip_log_likelihoods(graph, theta, held).mean() + 0.3
    assert spectral_radius_bound(graph.network, fitted.rewards(theta)) <= MARGIN


def test_joint_fit_beats_features_alone_on_held_out_trips(planted_corridors):
    graph, _, _, paths = planted_corridors
    train, held = trip_data(graph, paths[:1000]), trip_data(graph, paths[1000:])
    theta, delta = fit_with_residuals(graph, train, rounds=2, residual_iter=10)
    alone = MaxEntIRL(l2=1.0).fit(graph, train).theta_
    fitted = graph.with_segment_rewards(delta)
    assert trip_log_likelihoods(fitted, theta, held).mean() > trip_log_likelihoods(graph, alone, held).mean() + 0.3
    assert spectral_radius_bound(graph.network, fitted.rewards(theta)) <= MARGIN
