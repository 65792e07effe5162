"""The MaxEnt predictors against brute force, and the scoring loop on known answers."""

import numpy as np
import pytest

from models.evaluation.metrics import route_match
from models.evaluation.predictors import (
    LabelledTrips,
    MaxEntDestinations,
    MaxEntPerUser,
    MaxEntPopulation,
    WeightsPredictor,
)
from models.evaluation.scores import DestinationScores, score_destinations, score_routes
from models.maxent.destinations import SegmentIndex
from models.maxent.graph import TurnGraph
from models.network.features import turn_features
from models.network.planning import NoRouteError
from tests.models.brute import enumerate_paths
from tests.models.tiny import network_from_links, two_way


@pytest.fixture(scope="module")
def ring():
    nodes = {"A": (0, 0), "B": (300, 0), "C": (300, 300), "D": (0, 300)}
    links = [*two_way("A", "B"), *two_way("B", "C"), *two_way("C", "D"), *two_way("D", "A"), ("B", "D", {})]
    network, _, seg = network_from_links(nodes, links)
    return TurnGraph(network, turn_features(network)), seg


def test_maxent_path_and_turn_probabilities_match_enumeration(ring):
    graph, seg = ring
    network = graph.network
    theta = graph.theta_from({"constant": -2.5, "time_min": -1.0, "turn_left": -0.5})
    oracle = WeightsPredictor("fixed", lambda user, group: theta)
    trips = LabelledTrips([np.array([seg["A", "B"], seg["B", "C"]])], ["u"], ["g"])
    oracle.fit(graph, trips)
    origin = seg["A", "B"]
    enumerated = enumerate_paths(network, graph.rewards(theta), origin, floor=1e-16)
    for goal in range(network.n_segments):
        view = oracle.for_trip(origin, goal, "u", "g")
        ending = [(p, w) for p, w in zip(enumerated.paths, enumerated.weights, strict=True) if p[-1] == goal]
        total = sum(w for _, w in ending)
        for path, weight in ending[:5]:
            assert view.log_probability(np.array(path)) == pytest.approx(np.log(weight / total), rel=1e-6)
        # The MAP route is the heaviest enumerated path.
        heaviest = max(ending, key=lambda pw: pw[1])[0]
        assert tuple(view.route().tolist()) == heaviest
        # Turn probabilities out of any other segment sum to 1.
        for s in range(network.n_segments):
            if s != goal and network.turn_offsets[s + 1] > network.turn_offsets[s]:
                path = np.array([s])
                assert np.exp(view.turn_scores(path, 0)).sum() == pytest.approx(1.0, rel=1e-9)


def test_population_and_per_user_fits_answer_per_user(ring):
    graph, seg = ring
    paths = [np.array([seg["A", "B"], seg["B", "C"], seg["C", "D"]]), np.array([seg["A", "B"], seg["B", "D"]])]
    trips = LabelledTrips([paths[i % 2] for i in range(12)], [f"u{i % 2}" for i in range(12)], ["g"] * 12)
    population = MaxEntPopulation()
    population.fit(graph, trips)
    per_user = MaxEntPerUser(strengths=(1.0, 8.0), strength_sample=None, seed=0)
    per_user.fit(graph, trips)
    assert per_user.weights_ is not None and set(per_user.weights_.users) == {"u0", "u1"}
    # Each user's own weights make their own habit likelier than the shared weights do.
    for i, user in enumerate(("u0", "u1")):
        path = paths[i]
        own = per_user.for_trip(int(path[0]), int(path[-1]), user, "g").log_probability(path)
        shared = population.for_trip(int(path[0]), int(path[-1]), user, "g").log_probability(path)
        assert own > shared
    # An unseen user gets the group's weights.
    np.testing.assert_array_equal(per_user.theta_for("new", "g"), per_user.weights_.groups["g"])
    destinations = MaxEntDestinations(per_user)
    posterior = destinations.for_trip(int(paths[0][0]), "u0", "g").posterior(paths[0][:2])
    assert posterior.sum() == pytest.approx(1.0)


class Perfect:
    """Knows each test trip's path: routes it exactly and scores its true next segment highest."""

    name = "perfect"
    probabilistic = False

    def __init__(self, network, paths):
        self.network, self.paths = network, {(int(p[0]), int(p[-1])): p for p in paths}

    def fit(self, graph, trips):
        pass

    def for_trip(self, origin, goal, user, group):
        outer = self
        path = self.paths[origin, goal]

        class View:
            def route(self):
                if len(path) == 3:
                    raise NoRouteError("pretend")
                return path

            def log_probability(self, p):
                return float("nan")

            def turn_scores(self, p, step):
                span = slice(outer.network.turn_offsets[p[step]], outer.network.turn_offsets[p[step] + 1])
                return (outer.network.turn_targets[span] == p[step + 1]).astype(float)

        return View()


def test_scoring_a_perfect_predictor_gives_full_marks_and_counts_missing_routes(ring):
    graph, seg = ring
    paths = [
        np.array([seg["A", "B"], seg["B", "C"], seg["C", "D"], seg["D", "A"]]),
        np.array([seg["B", "A"], seg["A", "D"], seg["D", "C"]]),
    ]
    trips = LabelledTrips(paths, ["u", "u"], ["g", "g"])
    scores = score_routes(graph, Perfect(graph.network, paths), trips)
    assert scores.match.tolist() == [1.0, 0.0] and scores.no_route == 1
    summary = scores.summary()
    assert summary["turn_accuracy"] == 1.0 and summary["match_90"] == 0.5 and np.isnan(summary["log_probability"])
    assert scores.summary(np.array([True, False]))["matching"] == 1.0
    assert route_match(graph.network.length_m, paths[0], paths[0]) == 1.0


def test_destination_scoring_has_one_error_per_trip_and_fraction(ring):
    graph, seg = ring
    theta = graph.theta_from({"constant": -2.5, "time_min": -1.0})
    model = WeightsPredictor("fixed", lambda user, group: theta)
    path = np.array([seg["A", "B"], seg["B", "C"], seg["C", "D"], seg["D", "A"]])
    trips = LabelledTrips([path, path[:2]], ["u", "u"], ["g", "g"])
    model.fit(graph, trips)
    scores = score_destinations(graph, SegmentIndex(graph.network), MaxEntDestinations(model), trips)
    assert scores.top1_km.shape == (2, 9) and scores.expected_km.shape == (2, 9)
    assert np.all(scores.expected_km >= 0) and np.all(np.isfinite(scores.top1_km))
    # Calibration: the posterior's mass near the best point is a probability, more within the larger radius,
    # and the summary sets it beside the share of trips that end there.
    mass = scores.mass_near_point
    assert mass.shape == (2, 9, 2) and np.all((mass >= 0) & (mass <= 1 + 1e-9))
    assert np.all(mass[:, :, 1] >= mass[:, :, 0] - 1e-12)
    calibration = scores.summary()["calibration"]
    assert set(calibration) == {"300", "1000"}
    for r, radius in enumerate(("300", "1000")):
        np.testing.assert_allclose(calibration[radius]["predicted"], mass[:, :, r].mean(axis=0))
        observed = (scores.point_km <= int(radius) / 1000).mean(axis=0)
        np.testing.assert_allclose(calibration[radius]["observed"], observed)


def test_reliability_bins_pool_the_fractions_by_predicted_mass():
    fractions = (0.1, 0.9)
    point_km = np.array([[0.1, 2.0], [0.5, 0.2], [3.0, 0.25]])
    mass = np.zeros((3, 2, 2))
    mass[:, :, 0] = [[0.05, 0.95], [0.15, 0.12], [0.91, 0.99]]
    scores = DestinationScores("m", fractions, point_km, point_km, point_km, mass)
    mean, share, count = scores.reliability(0, bins=10)
    assert count.sum() == 6 and count[0] == 1 and count[1] == 2 and count[9] == 3
    assert mean[1] == pytest.approx(0.135) and share[1] == 0.5  # 0.5 km and 0.2 km: one within 300 m
    assert share[0] == 1.0  # 0.1 km
    assert share[9] == pytest.approx(1 / 3)  # 2.0, 0.25 (within) and 3.0 km
    assert np.isnan(mean[5]) and np.isnan(share[5])
