"""The trivial destination answers: current position and dead reckoning."""

import itertools

import numpy as np
import pytest

from models.evaluation.predictors import LabelledTrips
from models.evaluation.trivial import CurrentPosition, DeadReckoning
from models.maxent.destinations import SegmentIndex
from models.maxent.graph import TurnGraph
from models.network.features import turn_features
from tests.models.tiny import network_from_links, two_way

# A straight street of five 200 m blocks, west to east, both ways.
NODES = {name: (200.0 * i, 0.0) for i, name in enumerate("ABCDEF")}
LINKS = [link for a, b in zip("ABCDE", "BCDEF", strict=True) for link in two_way(a, b)]


@pytest.fixture(scope="module")
def street():
    network, _, segment = network_from_links(NODES, LINKS)
    return TurnGraph(network, turn_features(network)), segment


def east(segment, names):
    return np.array([segment[(a, b)] for a, b in itertools.pairwise(names)], dtype=np.int64)


def test_current_position_puts_everything_on_the_segment_reached(street):
    graph, segment = street
    model = CurrentPosition()
    model.fit(graph, LabelledTrips([east(segment, "ABCD")], ["u"], ["g"]))
    path = east(segment, "ABC")
    posterior = model.for_trip(int(path[0]), "u", "g").posterior(path)
    assert posterior.sum() == 1.0 and posterior[path[-1]] == 1.0


def test_dead_reckoning_goes_on_ahead_by_the_mean_residual_length(street):
    graph, segment = street
    index = SegmentIndex(graph.network)
    # Training trips of 3 and 5 blocks run 400 and 800 m from the middle of their first block to the middle of
    # their last; 200 m in, a trip goes on (400 + 800) / 2 − 200 = 400 m on average.
    model = DeadReckoning()
    model.fit(graph, LabelledTrips([east(segment, "ABCD"), east(segment, "ABCDEF")], ["u", "u"], ["g", "g"]))
    assert model.straightness == pytest.approx(1.0, abs=0.05)
    assert model.remaining_m(200.0) == pytest.approx(400.0)
    assert model.remaining_m(5000.0) == 0.0
    path = east(segment, "ABC")
    posterior = model.for_trip(int(path[0]), "u", "g").posterior(path)
    (predicted,) = np.nonzero(posterior)[0]
    # The prediction lies ahead (east) of the current segment, about 400 m on.
    ahead = index.xy[predicted, 0] - index.xy[path[-1], 0]
    assert 300.0 <= ahead <= 500.0
