"""The ECML/PKDD 2015 winner's MLP (``models.evaluation.ecml``) as a peer: it learns what the metadata and the
prefix say about where a trip ends, and answers through the destination predictor interface."""

import numpy as np
import pytest

pytest.importorskip("torch", reason="the peer MLP needs PyTorch: pip install 'procab[peers]'")
pytest.importorskip("sklearn", reason="the peer MLP's mean-shift needs scikit-learn: pip install 'procab[peers]'")

from models.evaluation.ecml import WinnerMLP
from models.evaluation.predictors import LabelledTrips
from models.evaluation.scores import score_destinations
from models.maxent.destinations import SegmentIndex
from models.maxent.graph import TurnGraph
from models.network.features import turn_features
from models.network.planning import RoutePlanner
from models.network.synthetic import synthetic_city


@pytest.fixture(scope="module")
def city():
    network, _ = synthetic_city(900, np.random.default_rng(3))
    return TurnGraph(network, turn_features(network))


def _trips(graph, n, seed):
    """Driver "east" always ends near the city's east edge, "west" near its west edge, from anywhere; their
    routes are the fastest ones. Trips start an hour apart."""
    rng = np.random.default_rng(seed)
    index = SegmentIndex(graph.network)
    x = index.xy[:, 0]
    east, west = np.flatnonzero(x > np.quantile(x, 0.93)), np.flatnonzero(x < np.quantile(x, 0.07))
    planner = RoutePlanner(graph.network, graph.network.length_m[graph.network.turn_targets] * 1.0, landmarks=0)
    paths, users = [], []
    while len(paths) < n:
        user = "east" if len(paths) % 2 else "west"
        origin = int(rng.integers(graph.network.n_segments))
        goal = int(rng.choice(east if user == "east" else west))
        try:
            path = planner.route(origin, goal).segments
        except Exception:
            continue
        if path.shape[0] >= 6:
            paths.append(path)
            users.append(user)
    starts = [1.8e9 + 3600.0 * i for i in range(n)]
    return LabelledTrips(paths, users, ["g"] * n, starts)


def test_the_mlp_learns_where_each_driver_goes(city):
    train, test = _trips(city, 240, 1), _trips(city, 40, 2)
    model = WinnerMLP(seed=0, epochs=60)
    model.fit(city, train)
    assert 2 <= model.centres_.shape[0] <= len(train)  # mean-shift clusters of the training ends
    assert 1 <= model.epochs_run_ <= 60
    index = SegmentIndex(city.network)
    view = model.for_trip(int(test.paths[0][0]), test.users[0], "g", test.starts[0])
    posterior = view.posterior(test.paths[0][:3])
    assert posterior.sum() == pytest.approx(1.0) and posterior.min() >= 0.0
    # Its best point is the probability-weighted centre, on the side of the city its driver goes to.
    width = float(np.ptp(index.xy[:, 0]))
    for path, user in zip(test.paths, test.users, strict=True):
        guess = model.for_trip(int(path[0]), user, "g").best_point(path[:2], posterior)
        assert (guess[0] > index.xy[:, 0].mean()) == (user == "east"), (user, guess, width)
    scores = score_destinations(city, index, model, test, fractions=(0.1, 0.9))
    # Knowing the driver, it is within a fraction of the city's width from the start.
    assert scores.point_km[:, 0].mean() * 1000.0 < 0.3 * width
    # Deterministic for a seed.
    again = WinnerMLP(seed=0, epochs=60)
    again.fit(city, train)
    np.testing.assert_allclose(
        again.for_trip(0, "east", "g").best_point(test.paths[0][:3], posterior),
        model.for_trip(0, "east", "g").best_point(test.paths[0][:3], posterior),
    )
