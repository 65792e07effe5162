"""Personalised route searches are guided by the network's landmarks, built once on the population
row's costs and lent, scaled to a lower bound, to every weights row's planner — with the same routes; a row
that routes often builds landmarks of its own."""

from __future__ import annotations

import numpy as np
import pytest

from app.db.tables import Network
from app.services.predictor import CacheLimits, Predictor
from app.services.registry import LANDMARKS, OWN_LANDMARKS_AFTER, OWN_LANDMARKS_SHARE
from models.network.planning import RoutePlanner


def test_every_weights_row_borrows_the_population_rows_landmarks_and_routes_alike(world):
    predictor = Predictor(world.data_dir)
    with world.factory() as session:
        network = session.get(Network, world.network_id)
        user = predictor.registry.resolve(session, network, world.user)
        assert user.served_from == "user"
        served = user.network
        # The user's row came first: its costs build the landmarks, until the population's row replaces them.
        assert served.lender is not None and served.lender_row == user.weights.weights_id
        first = served.lender.result(timeout=120)
        assert first.n_landmarks == LANDMARKS
        user = predictor.registry.resolve(session, network, world.user)  # lent at the next request
        assert user.weights.planner._landmarks[0] is first._landmarks[0]
        population = predictor.registry.resolve(session, network, None)
        assert population.served_from == "population" and served.lender_row == population.weights.weights_id
        assert served.lender_scope == "population"
        lender = served.lender.result(timeout=120)
        assert lender.n_landmarks == LANDMARKS and lender is not first
        predictor.registry.resolve(session, network, world.user)  # another user row does not replace the population's
        assert served.lender_row == population.weights.weights_id
        user = predictor.registry.resolve(session, network, world.user)  # lent at their next request
        population = predictor.registry.resolve(session, network, None)
    for resolved in (user, population):
        planner = resolved.weights.planner
        assert planner.n_landmarks == LANDMARKS and planner._landmarks[0] is lender._landmarks[0]
        alpha = planner._landmarks[2]
        assert alpha > 0 and (planner.turn_cost >= alpha * lender.turn_cost - 1e-12).all()
        plain = RoutePlanner(world.network, planner.turn_cost, landmarks=0)
        rng = np.random.default_rng(7)
        for _ in range(30):
            sources = rng.integers(0, world.network.n_segments, 3)
            targets = rng.integers(0, world.network.n_segments, 3)
            starts, ends = rng.normal(0, 2, 3), rng.normal(0, 2, 3)
            found, expected = (
                planner.cheapest_between(sources, starts, targets, ends),
                plain.cheapest_between(sources, starts, targets, ends),
            )
            assert (found is None) == (expected is None)
            if found is not None:
                total = starts[found[0]] + found[2].cost + ends[found[1]]
                assert total == pytest.approx(starts[expected[0]] + expected[2].cost + ends[expected[1]], rel=1e-9)
    assert population.weights.planner._landmarks[2] == pytest.approx(1.0)  # its own costs: α = 1


def test_a_row_that_routes_often_builds_landmarks_of_its_own_and_routes_alike(world):
    predictor = Predictor(world.data_dir)
    with world.factory() as session:
        network = session.get(Network, world.network_id)
        population = predictor.registry.resolve(session, network, None)
        lender = population.network.lender.result(timeout=120)
        user = predictor.registry.resolve(session, network, world.user)
        planner = user.weights.planner
        assert planner._landmarks[0] is lender._landmarks[0]  # lent, scaled
        before = predictor.registry._weights.nbytes
        served = user.network
        rng = np.random.default_rng(3)
        for _ in range(OWN_LANDMARKS_AFTER):
            assert user.weights.own_landmarks is None  # not before the row has routed that often
            a, b = world.network.node_lonlat[rng.integers(0, world.network.node_lonlat.shape[0], 2)]
            origins, destinations = served.endpoints("origin", *a), served.endpoints("destination", *b)
            predictor.routing.choose_endpoints(user, origins, destinations, "personalized")
        assert user.weights.searches == OWN_LANDMARKS_AFTER
        user.weights.own_landmarks.result(timeout=120)
        assert planner.n_landmarks == LANDMARKS and planner._landmarks[2] == 1.0
        assert planner._landmarks[0] is not lender._landmarks[0]
        # The cache weighs the row again: its own distances count now.
        assert (
            predictor.registry._weights.nbytes >= before + planner._landmarks[0].nbytes + planner._landmarks[1].nbytes
        )
        predictor.registry.resolve(session, network, world.user)  # lending again changes nothing
        assert planner._landmarks[2] == 1.0 and planner._landmarks[0] is not lender._landmarks[0]
        assert population.weights.own_landmarks is None  # the rows that did not route keep the lent ones
        plain = RoutePlanner(world.network, planner.turn_cost, landmarks=0)
        for _ in range(30):
            sources = rng.integers(0, world.network.n_segments, 3)
            targets = rng.integers(0, world.network.n_segments, 3)
            starts, ends = rng.normal(0, 2, 3), rng.normal(0, 2, 3)
            found = planner.cheapest_between(sources, starts, targets, ends)
            expected = plain.cheapest_between(sources, starts, targets, ends)
            assert (found is None) == (expected is None)
            if found is not None:
                total = starts[found[0]] + found[2].cost + ends[found[1]]
                assert total == pytest.approx(starts[expected[0]] + expected[2].cost + ends[expected[1]], rel=1e-9)


def test_own_landmarks_stay_within_their_share_of_the_weights_cache(world):
    # A cache so small that a quarter of it holds no landmark set: the row keeps the lent ones, and counts again.
    rows = world.network.n_segments * 2 * LANDMARKS * 8 / OWN_LANDMARKS_SHARE / 2**20
    predictor = Predictor(world.data_dir, CacheLimits(weights_memory_mb=0.9 * rows))
    with world.factory() as session:
        network = session.get(Network, world.network_id)
        user = predictor.registry.resolve(session, network, world.user)
        served = user.network
        rng = np.random.default_rng(4)
        for _ in range(OWN_LANDMARKS_AFTER):
            a, b = world.network.node_lonlat[rng.integers(0, world.network.node_lonlat.shape[0], 2)]
            predictor.routing.choose_endpoints(
                user, served.endpoints("origin", *a), served.endpoints("destination", *b), "personalized"
            )
        assert user.weights.own_landmarks is None and user.weights.searches == 0
