import numpy as np
import pytest

from models.evaluation.drivers import Driver, simulate_trips
from models.maxent.context import STRENGTHS, fit_context_weights
from models.maxent.learning import MaxEntIRL, trip_data, trip_log_likelihoods
from tests.models.cities import city_with_driver


@pytest.fixture(scope="module")
def city():
    return city_with_driver(8)


def _trips(graph, thetas, n, rng):
    paths, labels = [], []
    for label, theta in thetas.items():
        paths += [t.segments for t in simulate_trips(graph, [Driver(label, "g", theta)], n, rng)]
        labels += [label] * n
    return paths, labels


def test_contexts_that_drive_differently_get_weights_of_their_own(city):
    graph, base = city
    rng = np.random.default_rng(9)
    truth = {"rush": base + graph.theta_from({"turn_left": -1.5}), "night": base + graph.theta_from({"time_min": -1.5})}
    paths, labels = _trips(graph, truth, 150, rng)
    data = trip_data(graph, paths)
    population = MaxEntIRL(l2=1.0).fit(graph, data).theta_
    weights = fit_context_weights(graph, data, labels, population, rng=np.random.default_rng(0))
    assert set(weights.theta) == {"rush", "night"}
    assert weights.strength < STRENGTHS[-1]  # the held-out trips asked for weights of their own
    # each context's θ moved toward its own truth on the feature that sets it apart
    for label, feature in (("rush", "turn_left"), ("night", "time_min")):
        k = graph.feature_names.index(feature)
        assert abs(weights.theta[label][k] - truth[label][k]) < abs(population[k] - truth[label][k])
    # and explains later trips of its context better than the population does
    test_paths, _ = _trips(graph, truth, 80, rng)
    held = trip_data(graph, test_paths)
    own = np.concatenate(
        [
            trip_log_likelihoods(graph, weights.for_label(label, population), held.subset(np.arange(80) + 80 * k))
            for k, label in enumerate(truth)
        ]
    )
    assert own.mean() > trip_log_likelihoods(graph, population, held).mean() + 0.05
    assert weights.for_label("unseen", population) is population


def test_contexts_that_drive_alike_are_shrunk_to_the_population(city):
    graph, base = city
    rng = np.random.default_rng(10)
    paths, labels = _trips(graph, {"a": base, "b": base}, 120, rng)
    data = trip_data(graph, paths)
    population = MaxEntIRL(l2=1.0).fit(graph, data).theta_
    weights = fit_context_weights(graph, data, labels, population, rng=np.random.default_rng(0))
    assert weights.strength >= 256.0
    for theta in weights.theta.values():
        assert np.abs(theta - population).max() < 0.1
    with pytest.raises(ValueError, match="one entry per trip"):
        fit_context_weights(graph, data, labels[:-1], population, rng=np.random.default_rng(0))
