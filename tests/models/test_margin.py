"""The convergence margin: a certified bound on ρ(A), its gradient, and the barrier the fit adds."""

import math

import numpy as np
import pytest

from models.maxent.graph import TurnGraph
from models.maxent.margin import (
    MARGIN,
    inverse_perron,
    log_rho_gradient,
    margin_barrier,
    perron,
    spectral_radius_bound,
    turn_matrix,
    within,
)
from models.network.features import turn_features
from tests.models.test_partition import LINKS, SQUARE
from tests.models.tiny import network_from_links


@pytest.fixture(scope="module")
def square_graph():
    network, _, _ = network_from_links(SQUARE, LINKS)
    return TurnGraph(network, turn_features(network))


def dense_rho(network, rewards):
    return float(np.max(np.abs(np.linalg.eigvals(turn_matrix(network, rewards).toarray()))))


def test_the_bound_is_above_the_spectral_radius_and_tight(square_graph):
    network = square_graph.network
    rng = np.random.default_rng(3)
    for scale in (0.2, 1.0, 3.0):
        rewards = np.log(rng.uniform(0.05, 1.0, network.n_turns) * scale)
        exact = dense_rho(network, rewards)
        bound = spectral_radius_bound(network, rewards)
        assert exact <= bound + 1e-12
        assert bound <= exact * (1 + 1e-4)  # power iterations make it tight
        # Adding δ to every reward multiplies ρ by e^δ (what the fit's starting point relies on).
        assert spectral_radius_bound(network, rewards + 0.5) == pytest.approx(math.e**0.5 * bound, rel=1e-4)


def test_the_factorisation_certifies_rho_exactly_and_shift_invert_finds_it(square_graph):
    graph = square_graph
    network = graph.network
    rng = np.random.default_rng(11)
    for scale in (0.3, 0.9, 2.0):
        rewards = np.log(rng.uniform(0.05, 1.0, network.n_turns) * scale)
        exact = dense_rho(network, rewards)
        # Exactly: ρ < c iff I − A/c factorises with positive pivots, on both sides of ρ.
        assert within(graph.ordering, rewards, exact * 1.001) and not within(graph.ordering, rewards, exact * 0.999)
        found = inverse_perron(graph.ordering, network, rewards, max(exact * 1.05, 1e-9))
        assert found is not None and found.estimate == pytest.approx(exact, rel=1e-7)
        assert exact <= found.bound + 1e-12
        matrix = turn_matrix(network, rewards).toarray()
        assert np.allclose(matrix @ found.right, exact * found.right, rtol=1e-4, atol=1e-6 * found.right.max())
        assert np.allclose(matrix.T @ found.left, exact * found.left, rtol=1e-4, atol=1e-6 * found.left.max())
        assert inverse_perron(graph.ordering, network, rewards, exact * 0.99) is None
        # With the ordering, the stored bound is certified and tight.
        bound = spectral_radius_bound(network, rewards, ordering=graph.ordering)
        assert exact <= bound <= exact * (1 + 2e-4)


def test_gradient_of_log_rho_matches_finite_differences(square_graph):
    graph = square_graph
    theta = graph.theta_from({"length_km": -2.0, "constant": -1.2, "turn_left": -0.5, "turn_u": -1.0})
    rewards = graph.rewards(theta)
    analytic = log_rho_gradient(graph.network, graph.features.values, rewards, perron(graph.network, rewards))
    step = 1e-6
    for k, name in enumerate(graph.feature_names):
        delta = np.zeros(graph.n_features)
        delta[k] = step
        up = math.log(dense_rho(graph.network, graph.rewards(theta + delta)))
        down = math.log(dense_rho(graph.network, graph.rewards(theta - delta)))
        assert analytic[k] == pytest.approx((up - down) / (2 * step), abs=1e-5), name


def test_barrier_is_none_outside_and_pulls_inward_near_the_margin(square_graph):
    graph = square_graph
    base = graph.theta_from({"length_km": -2.0, "turn_left": -0.5, "turn_u": -1.0})
    constant = graph.feature_names.index("constant")
    rho_at_zero = spectral_radius_bound(graph.network, graph.rewards(base))
    # Shift the constant so ρ lands just inside, then just outside, the margin.
    inside, outside = base.copy(), base.copy()
    inside[constant] = math.log(MARGIN * 0.999 / rho_at_zero)
    outside[constant] = math.log(MARGIN * 1.001 / rho_at_zero)
    assert margin_barrier(graph.ordering, graph.network, graph.features.values, graph.rewards(outside)) is None
    near = margin_barrier(graph.ordering, graph.network, graph.features.values, graph.rewards(inside))
    far_theta = base.copy()
    far_theta[constant] = math.log(0.3 / rho_at_zero)
    far = margin_barrier(graph.ordering, graph.network, graph.features.values, graph.rewards(far_theta))
    assert near is not None and far is not None
    assert near[3] < MARGIN and far[3] < 0.31
    # The barrier pushes the per-decision constant down (costlier), hard near the margin, barely far from it.
    assert near[1][constant] < 0 and far[1][constant] < 0
    assert abs(near[1][constant]) > 100 * abs(far[1][constant])
    assert np.all(np.linalg.eigvalsh(near[2]) >= -1e-12)
