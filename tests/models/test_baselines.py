"""Each baseline on a tiny or small graph: exact answers, invariants, and the preferences it should learn."""

import itertools

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from models.evaluation.baselines import (
    BoltzmannActions,
    FixedCostRoutes,
    MarkovDestinations,
    MarkovRoutes,
    MaxMarginPlanning,
    Predestination,
    ReverseSearch,
    grid_cells,
)
from models.evaluation.drivers import planted_drivers, simulate_trips
from models.evaluation.predictors import LabelledTrips
from models.evaluation.scores import score_destinations, score_routes
from models.maxent.destinations import SegmentIndex
from models.maxent.graph import TurnGraph
from models.network.features import travel_time_s, turn_features
from models.network.synthetic import synthetic_city
from tests.models.tiny import network_from_links, two_way


@pytest.fixture(scope="module")
def square():
    """A 2 × 2 block grid of two-way streets (9 junctions, 24 segments)."""
    nodes = {f"{i}{j}": (200.0 * i, 200.0 * j) for i in range(3) for j in range(3)}
    links = []
    for i in range(3):
        for j in range(3):
            if i < 2:
                links += two_way(f"{i}{j}", f"{i + 1}{j}")
            if j < 2:
                links += two_way(f"{i}{j}", f"{i}{j + 1}")
    network, _, seg = network_from_links(nodes, links)
    return TurnGraph(network, turn_features(network)), seg


@pytest.fixture(scope="module")
def city():
    network, _ = synthetic_city(900, np.random.default_rng(3))
    return TurnGraph(network, turn_features(network))


def walk(seg, *names):
    """The segment path through junctions ``names``."""
    return np.array([seg[a, b] for a, b in itertools.pairwise(names)], dtype=np.int64)


def paths_from(network, origin, max_segments):
    """Every path (not only simple ones) of at most ``max_segments`` segments from ``origin``."""
    out, stack = [], [(origin,)]
    while stack:
        path = stack.pop()
        out.append(path)
        if len(path) < max_segments:
            last = path[-1]
            for j in range(network.turn_offsets[last], network.turn_offsets[last + 1]):
                stack.append((*path, int(network.turn_targets[j])))
    return out


def labelled(paths):
    return LabelledTrips(paths, ["u"] * len(paths), ["g"] * len(paths))


def test_fixed_cost_routes_are_the_cheapest_paths_and_their_first_turn_is_predicted(city):
    network = city.network
    fastest = FixedCostRoutes.fastest()
    fastest.fit(city, labelled([np.array([0])]))
    cost = travel_time_s(network)[network.turn_targets]
    matrix = sp.csr_matrix((cost, network.turn_targets, network.turn_offsets), shape=(network.n_segments,) * 2)
    rng = np.random.default_rng(0)
    for origin, goal in rng.integers(0, network.n_segments, (25, 2)):
        if origin == goal:
            continue
        view = fastest.for_trip(int(origin), int(goal), "u", "g")
        route = view.route()
        assert route[0] == origin and route[-1] == goal
        turns = network.path_turns(route)
        assert cost[turns].sum() == pytest.approx(dijkstra(matrix, indices=int(origin))[goal], rel=1e-9)
        best = np.argmax(view.turn_scores(route, 0))
        assert network.turn_targets[network.turn_offsets[origin] + best] == route[1]
        assert np.isnan(view.log_probability(route))


def test_fastest_and_shortest_differ_where_a_detour_is_faster():
    nodes = {"A": (0, 0), "B": (500, 0), "C": (250, 400)}
    links = [("A", "B", {"maxspeed": 20}), ("A", "C", {"maxspeed": 120}), ("C", "B", {"maxspeed": 120})]
    links += [("Z", "A", {"maxspeed": 50}), ("B", "Y", {"maxspeed": 50})]
    nodes |= {"Z": (-300, 0), "Y": (800, 0)}
    network, _, seg = network_from_links(nodes, links)
    graph = TurnGraph(network, turn_features(network))
    origin, goal = seg["Z", "A"], seg["B", "Y"]
    routes = {}
    for model in (FixedCostRoutes.fastest(), FixedCostRoutes.shortest()):
        model.fit(graph, labelled([np.array([origin])]))
        routes[model.name] = model.for_trip(origin, goal, "u", "g").route().tolist()
    assert routes["Fastest (free-flow time)"] == [origin, seg["A", "C"], seg["C", "B"], goal]
    assert routes["Shortest (distance)"] == [origin, seg["A", "B"], goal]


def test_markov_probabilities_are_smoothed_counts_that_sum_to_one(square):
    graph, seg = square
    network = graph.network
    trips = [walk(seg, "00", "10", "20", "21"), walk(seg, "00", "10", "20", "21"), walk(seg, "00", "10", "11", "21")]
    for order in (1, 2):
        model = MarkovRoutes(order, 3, alpha=1.0)
        model.fit(graph, labelled(trips))
        # P1 at segment 00→10: 3 visits, 2 went on to 20 and 1 to 11; add-1 toward uniform over its turns.
        at = seg["00", "10"]
        span = slice(network.turn_offsets[at], network.turn_offsets[at + 1])
        degree = span.stop - span.start
        p1 = model.tables.p1[span]
        targets = network.turn_targets[span].tolist()
        assert p1[targets.index(seg["10", "20"])] == pytest.approx((2 + 1 / degree) / 4)
        assert p1[targets.index(seg["10", "11"])] == pytest.approx((1 + 1 / degree) / 4)
        for goal in (seg["20", "21"], seg["01", "00"]):
            view = model.for_trip(seg["00", "10"], goal, "u", "g")
            for path in (walk(seg, "00", "10", "20", "21"), walk(seg, "01", "11", "10", "00")):
                for step in range(len(path)):
                    assert np.exp(view.turn_scores(path, step)).sum() == pytest.approx(1.0)


@pytest.mark.parametrize("order", [1, 2])
def test_markov_route_is_the_most_probable_chain(square, order):
    graph, seg = square
    network = graph.network
    rng = np.random.default_rng(order)
    trips = [walk(seg, "00", "10", "20", "21", "22"), walk(seg, "00", "01", "11", "21", "22")]
    trips += [walk(seg, "02", "12", "11", "10", "20"), walk(seg, "20", "21", "11", "01")]
    model = MarkovRoutes(order, 2)
    model.fit(graph, labelled(trips))
    for origin in rng.choice(network.n_segments, 4, replace=False):
        candidates = paths_from(network, int(origin), 10)
        for goal in rng.choice(network.n_segments, 4, replace=False):
            if goal == origin:
                continue
            view = model.for_trip(int(origin), int(goal), "u", "g")
            ending = [np.array(p) for p in candidates if p[-1] == goal]
            best = max(view.log_probability(p) for p in ending)
            route = view.route()
            assert route[0] == origin and route[-1] == goal and len(route) <= 10  # within the enumeration
            assert view.log_probability(route) == pytest.approx(best, abs=1e-9)


def test_markov_conditioning_on_the_destination_cell_tells_trips_apart(square):
    graph, seg = square
    network = graph.network
    east = walk(seg, "00", "10", "20", "21")  # leaves 00→10 straight on to the east…
    north = walk(seg, "00", "10", "11", "12")  # …or turns north, by destination
    trips = [east] * 5 + [north] * 4
    start = seg["00", "10"]
    predicted = {}
    for grid in (1, 2):
        model = MarkovRoutes(1, grid)
        model.fit(graph, labelled(trips))
        for name, path in (("east", east), ("north", north)):
            view = model.for_trip(int(path[0]), int(path[-1]), "u", "g")
            j = np.argmax(view.turn_scores(path, 0))
            predicted[grid, name] = int(network.turn_targets[network.turn_offsets[start] + j])
    cells = grid_cells(SegmentIndex(network).xy, 2)
    assert cells[east[-1]] != cells[north[-1]]
    assert predicted[1, "east"] == predicted[1, "north"] == seg["10", "20"]  # unconditioned: the majority
    assert predicted[2, "east"] == seg["10", "20"] and predicted[2, "north"] == seg["10", "11"]


@pytest.mark.parametrize("order", [1, 2])
def test_markov_destinations_are_the_chains_absorption(square, order):
    graph, seg = square
    network = graph.network
    trips = [walk(seg, "00", "10", "20", "21")] * 6 + [walk(seg, "00", "10", "11")] * 2
    model = MarkovDestinations(order)
    model.fit(graph, labelled(trips))
    prefix = walk(seg, "00", "10", "20")
    ends = model.absorption(prefix)
    assert ends.sum() == pytest.approx(1.0) and ends.min() >= 0.0
    # Independently: push the start distribution through the chain step by step (a power series).
    m = network.n_segments
    if order == 1:
        go = (1 - model.stop1)[network.turn_sources] * model.p1
        step = sp.csr_matrix((go, (network.turn_sources, network.turn_targets)), shape=(m, m))
        state = np.zeros(m)
        state[prefix[-1]] = 1.0
        series = np.zeros(m)
        for _ in range(3000):
            series += state * model.stop1
            state = step.T @ state
    else:
        pairs = MarkovRoutes(2, 1)  # the same smoothed second-order table, from the route model
        pairs.fit(graph, labelled(trips))
        _, p2 = pairs.tables.for_cell(0)
        lg = pairs.line
        go = (1 - model.stop2)[lg.first] * p2
        step = sp.csr_matrix((go, (lg.first, lg.second)), shape=(network.n_turns,) * 2)
        state = np.zeros(network.n_turns)
        state[network.turn_ids(prefix[:1], prefix[1:])[0]] = 1.0
        series = np.zeros(m)
        for _ in range(3000):
            series += np.bincount(network.turn_targets, weights=state * model.stop2, minlength=m)
            state = step.T @ state
    np.testing.assert_allclose(ends, series / series.sum(), atol=1e-9)
    # The trips seen from here mostly ended at 20→21.
    assert int(np.argmax(ends)) == seg["20", "21"]


def planted(graph, generator, seed, *, trips_per_driver=25, noise=None):
    rng = np.random.default_rng(seed)
    weights = {"time_min": -1.0, "turn_left": -2.0, "turn_right": -0.3, "turn_u": -4.0, "constant": -0.5}
    _, _, drivers = planted_drivers(graph, 1, 3, rng, base=weights, group_spread=0.0, user_spread=0.0)
    trips = simulate_trips(graph, drivers, trips_per_driver, rng, generator=generator)
    paths = [t.segments for t in trips if t.segments.shape[0] >= 2]
    cut = int(0.75 * len(paths))
    return labelled(paths[:cut]), labelled(paths[cut:])


def test_boltzmann_objective_gradient_matches_finite_differences(city):
    train, _ = planted(city, "maxent", 1, trips_per_driver=3)
    model = BoltzmannActions()
    paths = [np.asarray(p) for p in train.paths]
    rng = np.random.default_rng(0)
    theta = city.theta_from({"time_min": -1.2, "turn_left": -0.7, "constant": -0.3, "signals": -0.2})
    start = np.zeros(city.n_features)
    _value, gradient = model.objective(city, paths, theta, start)
    for _ in range(4):
        direction = rng.normal(size=city.n_features)
        h = 1e-6
        up, _ = model.objective(city, paths, theta + h * direction, start)
        down, _ = model.objective(city, paths, theta - h * direction, start)
        assert (up - down) / (2 * h) == pytest.approx(gradient @ direction, rel=1e-4, abs=1e-6)


def test_learned_cost_baselines_learn_to_avoid_left_turns_and_beat_fastest(city):
    train, test = planted(city, "noisy_cost", 2)
    fastest = FixedCostRoutes.fastest()
    fastest.fit(city, train)
    base = score_routes(city, fastest, test).summary()["matching"]
    left = city.feature_names.index("turn_left")
    time = city.feature_names.index("time_min")
    for model in (BoltzmannActions(seed=0), MaxMarginPlanning(seed=0)):
        model.fit(city, train)
        scores = score_routes(city, model, test)
        # Left turns cost extra driving time, at least 6 s' worth (2 minutes were planted; fastest charges
        # nothing for them, and max-margin planning only moves θ until the demonstrations win by the margin).
        assert model.theta_[left] < 0 and model.theta_[left] / model.theta_[time] > 0.1, model.name
        assert scores.summary()["matching"] > base + 0.03, model.name
        if model.probabilistic:
            view = model.for_trip(int(test.paths[0][0]), int(test.paths[0][-1]), "u", "g")
            for step in range(len(test.paths[0]) - 1):
                assert np.exp(view.turn_scores(test.paths[0], step)).sum() == pytest.approx(1.0)
            assert np.isfinite(scores.summary()["log_probability"])


def test_predestination_learns_efficiency_and_narrows_down_with_more_of_the_trip(city):
    train, test = planted(city, "maxent", 3, trips_per_driver=30)
    model = Predestination(cell_m=300.0)
    model.fit(city, train)
    assert 0.5 < model.efficiency_ < 0.99
    view = model.for_trip(int(test.paths[0][0]), "u", "g")
    posterior = view.posterior(test.paths[0][:3])
    assert posterior.sum() == pytest.approx(1.0) and posterior.min() >= 0.0
    scores = score_destinations(city, SegmentIndex(city.network), model, test, fractions=(0.1, 0.9))
    early, late = scores.expected_km.mean(axis=0)
    assert late < early


def test_reverse_search_to_several_goals_is_the_cost_to_the_nearest(city):
    network = city.network
    cost = travel_time_s(network)[network.turn_targets]
    search = ReverseSearch(network)
    goals = np.array([3, 40, 77])
    together, _ = search.to_goal(cost, goals)
    apart = np.min([search.to_goal(cost, int(g))[0] for g in goals], axis=0)
    np.testing.assert_allclose(together, apart)
