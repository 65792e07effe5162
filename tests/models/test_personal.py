import numpy as np
import pytest

from models.evaluation.drivers import Driver, simulate_trips
from models.evaluation.personal import (
    POPULATION,
    DriverSignalTask,
    model_names,
    paired_gain,
    summarise_signal,
)
from models.maxent.learning import trip_data
from models.maxent.margin import MARGIN, spectral_radius_bound
from tests.models.cities import city_with_driver

STRENGTHS = (0.0, 4.0, 64.0)
RESIDUALS = (1.0, 8.0)


def test_paired_gain_is_the_pooled_mean_with_a_driver_bootstrap():
    rng = np.random.default_rng(0)
    gain = paired_gain("m", np.array([3.0, 2.0, 6.0, 1.0]), np.array([3, 1, 2, 1]), rng)
    assert gain.per_trip == pytest.approx(12.0 / 7.0)
    assert 0.0 < gain.low < gain.per_trip < gain.high
    assert (gain.drivers, gain.trips, gain.wins, gain.losses) == (4, 7, 4, 0)
    assert gain.significant
    mixed = paired_gain("m", np.array([1.0, -1.0, 0.5, -0.5, 0.0]), np.ones(5, dtype=np.int64), rng)
    assert mixed.low < 0.0 < mixed.high and not mixed.significant
    assert (mixed.wins, mixed.losses) == (2, 2)
    with pytest.raises(ValueError, match="held-out trip"):
        paired_gain("m", np.array([1.0]), np.array([0]), rng)


@pytest.fixture(scope="module")
def city():
    return city_with_driver(5)


def _drivers_trips(graph, thetas, rng, n_train=30, n_test=12, rewards_graphs=None):
    """Per driver: (train TripData, test TripData, test paths), each driver's trips drawn from their own θ
    (on their own graph when ``rewards_graphs`` gives one: a driver's own residuals)."""
    out = []
    for k, theta in enumerate(thetas):
        own = graph if rewards_graphs is None else rewards_graphs[k]
        paths = [t.segments for t in simulate_trips(own, [Driver(k, "g", theta)], n_train + n_test, rng)]
        train, test = paths[:n_train], paths[n_train:]
        out.append((trip_data(graph, train), trip_data(graph, test), tuple(test)))
    return out


def _signal(graph, population, drivers):
    names = model_names(STRENGTHS, RESIDUALS)
    scores = [
        DriverSignalTask(train, test, paths, population, STRENGTHS, RESIDUALS).run(graph)
        for train, test, paths in drivers
    ]
    counts = [train.n_trips for train, _, _ in drivers]
    return summarise_signal(list(range(len(drivers))), counts, scores, names, np.random.default_rng(1))


def test_drivers_who_drive_like_the_population_show_no_signal(city):
    graph, population = city
    drivers = _drivers_trips(graph, [population] * 5, np.random.default_rng(2))
    signal = _signal(graph, population, drivers)
    assert signal.candidates[0].model == POPULATION
    assert signal.candidates[0].log_likelihood.per_trip == 0.0
    assert not signal.found
    by_name = {c.model: c for c in signal.candidates}
    # no shrinkage overfits 30 trips: worse than the population, clearly
    assert by_name["own θ, no shrinkage"].log_likelihood.high < 0.0
    # strong shrinkage is the population, nearly
    assert abs(by_name["own θ, strength 64"].log_likelihood.per_trip) < 0.05


def test_drivers_with_weights_of_their_own_show_the_signal_in_theta(city):
    graph, population = city
    rng = np.random.default_rng(3)
    thetas = []
    # each driver avoids something of their own: left turns, right turns, time, signals, distance
    dislikes = ("turn_left", "turn_right", "time_min", "signals", "length_km")
    for feature in dislikes:
        theta = population + graph.theta_from({feature: -1.5})
        assert spectral_radius_bound(graph.network, graph.rewards(theta), ordering=graph.ordering) <= MARGIN
        thetas.append(theta)
    signal = _signal(graph, population, _drivers_trips(graph, thetas, rng))
    assert signal.found
    by_name = {c.model: c for c in signal.candidates}
    assert by_name["own θ, strength 4"].log_likelihood.low > 0.0
    assert signal.best.model.startswith("own θ")
    assert by_name["own θ, strength 4"].log_likelihood.wins >= 3  # most drivers


def test_favourite_streets_show_the_signal_in_residuals(city):
    graph, population = city
    rng = np.random.default_rng(4)
    m = graph.network.n_segments
    graphs, thetas = [], []
    for _ in range(5):
        favourite = np.zeros(m)
        favourite[rng.choice(m, size=m // 6, replace=False)] = 1.2  # streets this driver seeks out
        own = graph.with_segment_rewards(favourite - 0.2)
        assert spectral_radius_bound(own.network, own.rewards(population), ordering=own.ordering) <= MARGIN
        graphs.append(own)
        thetas.append(population)
    signal = _signal(graph, population, _drivers_trips(graph, thetas, rng, rewards_graphs=graphs))
    by_name = {c.model: c for c in signal.candidates}
    best_residual = max(
        (c for c in signal.candidates if "residuals" in c.model), key=lambda c: c.log_likelihood.per_trip
    )
    assert best_residual.log_likelihood.low > 0.0
    assert best_residual.log_likelihood.per_trip > by_name["own θ, strength 4"].log_likelihood.per_trip
    assert best_residual.route_match.per_trip >= 0.0
