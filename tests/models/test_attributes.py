"""Attribute features (seed 3.5): the encoding, the objective against finite differences, the fit
against the plain MaxEnt fit it reduces to, and planted attributes that do and do not drive preferences."""

from __future__ import annotations

import numpy as np
import pytest

from models.evaluation.drivers import planted_attribute_drivers, simulate_trips
from models.maxent.attributes import (
    OTHER,
    AttributeEncoding,
    _Objective,
    choose_strength,
    crossed_features,
    encode_drivers,
    fit_attribute_weights,
    fit_encoding,
)
from models.maxent.graph import TurnGraph
from models.maxent.learning import MaxEntIRL, trip_data, trip_log_likelihoods
from models.network.features import turn_features
from models.network.synthetic import synthetic_city


def test_encoding_bands_numbers_keeps_common_levels_and_reads_missing_values():
    records = [{"age": str(a), "vehicle": v} for a, v in zip(range(20, 60), ["car", "van"] * 20, strict=True)]
    records += [{"age": "", "vehicle": "bus"}, {"vehicle": "tram"}, {"age": "old", "vehicle": None}]
    encoding = fit_encoding(records, ["age", "vehicle"])
    age, vehicle = encoding.columns
    assert age.kind == "numeric" and len(age.levels) == 4 and list(age.edges) == sorted(age.edges)
    counts = np.bincount([age.level(r["age"]) for r in records[:40]], minlength=4)
    assert counts.min() >= 9, counts  # quantile bands hold about as many drivers each
    assert vehicle.kind == "categorical" and vehicle.levels == ("car", "van", OTHER)  # bus and tram: too rare
    assert vehicle.level("tram") == vehicle.levels.index(OTHER) and vehicle.level(" van ") == 1
    assert age.level("") == -1 and age.level("old") == -1 and age.level(None) == -1
    assert age.level(19) == 0 and age.level(99) == 3
    z = encoding.indicators({"age": 99, "vehicle": "car"})
    assert z.tolist() == [0, 0, 0, 1, 1, 0, 0]
    assert encoding.indicators({}).sum() == 0 and encoding.key({}) == "-"
    assert encoding.key({"vehicle": "van", "age": 21}) == f"age={age.levels[0]};vehicle=van"
    assert AttributeEncoding.from_json(encoding.to_json()) == encoding
    with pytest.raises(ValueError, match="no user has a value"):
        fit_encoding(records, ["height"])
    few = fit_encoding([{"seats": s} for s in ("2", "4", "4", "5", "2", "4")], ["seats"])
    assert few.columns[0].kind == "categorical" and few.columns[0].levels == ("4", OTHER)


@pytest.fixture(scope="module")
def attribute_city():
    rng = np.random.default_rng(3)
    network, _ = synthetic_city(700, rng)
    graph = TurnGraph(network, turn_features(network))
    return graph, rng


def test_the_objectives_gradient_is_its_derivative(attribute_city):
    """The mean of the per-trip scores mapped into φ, minus the priors, against central differences."""
    graph, rng = attribute_city
    people = planted_attribute_drivers(graph, 12, rng)
    trips = simulate_trips(graph, people, 3, rng, min_distance_m=500.0)
    data = trip_data(graph, [t.segments for t in trips])
    encoding = fit_encoding([p.attributes for p in people], ["age", "vehicle"])
    cell_of, indicators, _ = encode_drivers(encoding, [p.attributes for p in people])
    index = {p.user: u for u, p in enumerate(people)}
    crossed = crossed_features(graph, ["time_min", "turn_left"])
    objective = _Objective(graph, data, cell_of[[index[t.user] for t in trips]], indicators, crossed, 1.0, 5.0)
    pooled = MaxEntIRL(l2=1.0).fit(graph, data).theta_
    phi = np.concatenate([pooled, rng.normal(0, 0.05, indicators.shape[1] * crossed.shape[0])])
    _, scores = objective(phi)
    gradient = objective.weights @ scores - objective.penalty * phi
    for k in [0, 1, graph.n_features - 1, graph.n_features, phi.shape[0] - 1]:
        h = np.zeros_like(phi)
        h[k] = 1e-5
        numeric = (objective(phi + h)[0] - objective(phi - h)[0]) / 2e-5
        assert gradient[k] == pytest.approx(numeric, rel=1e-4, abs=1e-6), k


def test_with_one_combination_and_no_effects_it_is_the_maxent_fit(attribute_city):
    graph, rng = attribute_city
    people = planted_attribute_drivers(graph, 6, rng)
    trips = simulate_trips(graph, people, 25, rng, min_distance_m=500.0)
    data = trip_data(graph, [t.segments for t in trips])
    plain = MaxEntIRL(l2=1.0, tol=1e-7).fit(graph, data).theta_
    fitted = fit_attribute_weights(
        graph, data, np.zeros(data.n_trips, dtype=np.int64), np.ones((1, 2)), crossed=crossed_features(graph),
        start=0.5 * plain, strength=1e12, tol=1e-6,
    )  # fmt: skip
    assert fitted.converged
    # The same optimum: the same training log-likelihood, and θ up to the flat directions' slack.
    from models.maxent.learning import mean_log_likelihood

    want, got = mean_log_likelihood(graph, plain, data)[0], mean_log_likelihood(graph, fitted.theta0, data)[0]
    assert got == pytest.approx(want, abs=1e-5)
    np.testing.assert_allclose(fitted.theta0, plain, atol=2e-2)
    assert np.abs(fitted.effects).max() < 1e-6


@pytest.mark.parametrize("relevant", [True, False])
def test_planted_attributes_predict_drivers_without_trips(attribute_city, relevant):
    """Drivers whose age and vehicle drive their weights: new drivers with no trips are predicted better
    from their attributes than by the population's θ. Attributes that say nothing: the strength chosen by
    held-out drivers switches the effects off, and new drivers are predicted no worse."""
    graph, _ = attribute_city
    rng = np.random.default_rng(7 if relevant else 8)
    people = planted_attribute_drivers(graph, 50, rng, relevant=relevant, spread=0.7)
    old, new = people[:36], people[36:]
    trips = simulate_trips(graph, old, 12, rng, min_distance_m=500.0)
    held = simulate_trips(graph, new, 8, rng, min_distance_m=500.0)
    data = trip_data(graph, [t.segments for t in trips])
    encoding = fit_encoding([p.attributes for p in people], ["age", "vehicle"])
    cell_of, indicators, _ = encode_drivers(encoding, [p.attributes for p in people])
    index = {p.user: u for u, p in enumerate(people)}
    owner = np.array([index[t.user] for t in trips], dtype=np.int64)
    pooled = MaxEntIRL(l2=1.0).fit(graph, data).theta_
    crossed = crossed_features(graph)
    strength, scores = choose_strength(graph, data, owner, cell_of[:36], indicators, crossed=crossed, start=pooled,
                                       rng=np.random.default_rng(0))  # fmt: skip
    fitted = fit_attribute_weights(graph, data, cell_of[owner], indicators, crossed=crossed, start=pooled,
                                   strength=strength)  # fmt: skip
    gain = []
    for person in new:
        test = trip_data(graph, [t.segments for t in held if t.user == person.user])
        theta = fitted.certified_theta(graph, indicators[cell_of[index[person.user]]])
        gain.append(trip_log_likelihoods(graph, theta, test).mean() - trip_log_likelihoods(graph, pooled, test).mean())
    if relevant:
        assert strength < 1e9 and np.mean(gain) > 0.3, (strength, scores, np.mean(gain))
    else:
        assert np.mean(gain) > -0.05, (strength, scores, np.mean(gain))
