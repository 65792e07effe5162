import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import bellman_ford, dijkstra

from models import kernels
from models.errors import DivergentRewardError
from models.network.features import travel_time_s, turn_features
from models.network.planning import NoRouteError, RoutePlanner, profile_turn_costs
from models.network.synthetic import synthetic_city
from tests.models.brute import enumerate_paths
from tests.models.tiny import network_from_links, two_way


@pytest.fixture(scope="module")
def city():
    network, _ = synthetic_city(2500, np.random.default_rng(8))
    features = turn_features(network)
    theta = np.zeros(len(features.names))
    for name, value in {"constant": -0.8, "time_min": -1.5, "turn_left": -0.6, "turn_u": -3.0, "signals": -0.4}.items():
        theta[features.names.index(name)] = value
    return network, -(features.values @ theta)


def graph(network, cost):
    return sp.csr_matrix((cost, network.turn_targets, network.turn_offsets), shape=(network.n_segments,) * 2)


def test_routes_are_cheapest_paths(city):
    network, cost = city
    planner = RoutePlanner(network, cost)
    rng = np.random.default_rng(0)
    for origin, goal in rng.integers(0, network.n_segments, (40, 2)):
        route = planner.route(int(origin), int(goal))
        expected = dijkstra(graph(network, cost), indices=int(origin))[goal]
        assert route.cost == pytest.approx(expected, rel=1e-12, abs=1e-9)
        assert route.segments[0] == origin and route.segments[-1] == goal
        # The route is a connected path whose turns are the ones named.
        np.testing.assert_array_equal(network.path_turns(route.segments), route.turns)
        assert route.cost == pytest.approx(cost[route.turns].sum())


def test_route_to_itself_is_empty(city):
    network, cost = city
    route = RoutePlanner(network, cost).route(5, 5)
    assert route.segments.tolist() == [5] and route.cost == 0.0


def test_map_route_is_the_most_probable_enumerated_path():
    nodes = {"A": (0, 0), "B": (100, 0), "C": (100, 100), "D": (0, 100)}
    links = [
        *two_way("A", "B", way=1),
        *two_way("B", "C", way=2),
        *two_way("C", "D", way=3),
        *two_way("D", "A", way=4),
        ("B", "D", {"way": 5, "oneway": True}),
    ]
    network, _, seg = network_from_links(nodes, links)
    rewards = np.log(np.random.default_rng(1).uniform(0.02, 0.2, network.n_turns))
    planner = RoutePlanner(network, -rewards)
    enumerated = enumerate_paths(network, rewards, seg["A", "B"], floor=1e-12)
    for goal in range(network.n_segments):
        candidates = [(w, p) for p, w in zip(enumerated.paths, enumerated.weights, strict=True) if p[-1] == goal]
        best_weight, best_path = max(candidates)
        route = planner.route(seg["A", "B"], goal)
        assert tuple(route.segments.tolist()) == best_path
        assert np.exp(-route.cost) == pytest.approx(best_weight, rel=1e-12)


def test_alternatives_differ_and_come_cheapest_first(city):
    network, cost = city
    planner = RoutePlanner(network, cost)
    origin, goal = 3, network.n_segments - 10
    routes = planner.alternatives(origin, goal, 3)
    assert 1 <= len(routes) <= 3
    assert routes[0].cost == pytest.approx(planner.route(origin, goal).cost)
    assert [r.cost for r in routes] == sorted(r.cost for r in routes)
    length = network.length_m
    for i, a in enumerate(routes):
        for b in routes[:i]:
            shared = length[np.intersect1d(a.segments, b.segments)].sum()
            assert shared <= 0.7 * length[a.segments].sum() + 1e-6
    assert len(routes) >= 2  # a city grid always has a meaningfully different way


def test_negative_costs_are_reweighted_not_refused(city):
    network, cost = city
    shifted = cost - 0.9  # some turns now pay the driver, yet no cycle does
    assert shifted.min() < 0
    planner = RoutePlanner(network, shifted)
    expected = bellman_ford(graph(network, shifted), indices=0)
    for goal in (10, 500, 2000):
        assert planner.route(0, goal).cost == pytest.approx(expected[goal], rel=1e-9, abs=1e-9)
    with pytest.raises(DivergentRewardError):
        RoutePlanner(network, cost - 10.0)


def test_profiles_use_the_same_search(city):
    network, _ = city
    for profile, unit in (("fastest", travel_time_s(network)), ("shortest", network.length_m)):
        cost = profile_turn_costs(network, profile, travel_time_s(network))
        route = RoutePlanner(network, cost).route(0, 1000)
        assert route.cost == pytest.approx(dijkstra(graph(network, cost), indices=0)[1000])
        assert route.cost == pytest.approx(unit[route.segments[1:]].sum())
    with pytest.raises(ValueError, match="unknown profile"):
        profile_turn_costs(network, "scenic", travel_time_s(network))


def test_unreachable_goal_raises():
    nodes = {"A": (0, 0), "B": (100, 0), "C": (200, 0)}
    network, _, seg = network_from_links(nodes, [("A", "B", {"oneway": True}), ("B", "C", {"oneway": True})])
    planner = RoutePlanner(network, np.ones(network.n_turns))
    assert planner.route(seg["A", "B"], seg["B", "C"]).segments.tolist() == [0, 1]
    with pytest.raises(NoRouteError):
        planner.route(seg["B", "C"], seg["A", "B"])
    # No landmark reaches every segment both ways here: building them keeps none, and nothing is claimed.
    unguided = RoutePlanner(network, np.ones(network.n_turns), landmarks=0)
    unguided.build_landmarks(4)
    assert unguided.n_landmarks == 0 and not unguided._owns_landmarks
    assert unguided.route(seg["A", "B"], seg["B", "C"]).segments.tolist() == [0, 1]


def test_the_compiled_potential_matches_bellman_ford_and_makes_every_reduced_cost_non_negative():
    import scipy.sparse as sp
    from scipy.sparse.csgraph import bellman_ford

    from models.kernels import Sparse, feasible_potential
    from models.network.synthetic import synthetic_city

    rng = np.random.default_rng(4)
    network, _ = synthetic_city(1500, rng)
    base = network.length_m[network.turn_targets]
    shift = rng.normal(0, 300.0, network.n_segments)  # same cycle costs, many negative turns
    cost = base + shift[network.turn_sources] - shift[network.turn_targets]
    assert (cost < 0).mean() > 0.2
    potential, feasible = feasible_potential(Sparse(network.turn_offsets, network.turn_targets, cost))
    assert feasible
    reduced = cost + potential[network.turn_sources] - potential[network.turn_targets]
    assert reduced.min() > -1e-6
    m = network.n_segments
    rows = np.concatenate([network.turn_sources, np.full(m, m)])
    cols = np.concatenate([network.turn_targets, np.arange(m)])
    weights = np.concatenate([cost, np.full(m, 1e-300)])
    expected = bellman_ford(sp.csr_matrix((weights, (rows, cols)), shape=(m + 1, m + 1)), indices=m)[:m]
    np.testing.assert_allclose(potential, np.minimum(expected, 0.0), atol=1e-6)
    cost[network.turn_offsets[0]] = -1e9  # a negative cycle through the first turn's segments
    assert not feasible_potential(Sparse(network.turn_offsets, network.turn_targets, cost))[1]


def all_pairs_costs(network, cost):
    """(m, m) the cheapest route's cost between every pair (Bellman–Ford when some costs are negative)."""
    if cost.min() < 0:
        return bellman_ford(graph(network, cost + 1e-300 * (cost == 0)), directed=True)
    return dijkstra(graph(network, cost + 1e-300 * (cost == 0)))


def check_cheapest_pairs(network, planner, distances, rng, rounds):
    """``cheapest_between`` over random starts and ends priced N(0, 5) is the brute-force minimum, with a
    connected route between the pair it names."""
    for _ in range(rounds):
        sources = rng.integers(0, network.n_segments, rng.integers(1, 5))
        targets = rng.integers(0, network.n_segments, rng.integers(1, 5))
        starts, ends = rng.normal(0, 5, sources.shape[0]), rng.normal(0, 5, targets.shape[0])
        totals = starts[:, None] + distances[np.ix_(sources, targets)] + ends[None, :]
        found = planner.cheapest_between(sources, starts, targets, ends)
        assert (found is None) == (not np.isfinite(totals).any())
        if found is None:
            continue
        i, j, route = found
        assert route.segments[0] == sources[i] and route.segments[-1] == targets[j]
        np.testing.assert_array_equal(network.path_turns(route.segments), route.turns)
        assert route.cost == pytest.approx(planner.turn_cost[route.turns].sum())
        assert starts[i] + route.cost + ends[j] == pytest.approx(totals.min(), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("landmarks", [0, 6])
@pytest.mark.parametrize("shift", [0.0, -0.3])
def test_cheapest_pair_over_many_starts_and_ends_is_the_brute_force_minimum(city, shift, landmarks):
    """Every pair priced start + route + end (prices of both signs), against all-pairs Dijkstra; ``shift``
    makes some turn costs negative, so the search runs on reweighted costs; with landmarks it is an A*
    towards the set of ends (the same minimum)."""
    network, cost = city
    cost = cost + shift * np.random.default_rng(3).random(cost.shape[0]) * (cost > 1.0)
    planner = RoutePlanner(network, cost, landmarks=landmarks)
    check_cheapest_pairs(network, planner, all_pairs_costs(network, cost), np.random.default_rng(4), 60)


def settled(planner: RoutePlanner) -> int:
    """Segments a planner's searches reach over 30 fixed random pairs (how much it searches)."""
    network, total = planner.network, 0
    for origin, goal in np.random.default_rng(5).integers(0, network.n_segments, (30, 2)):
        distance = np.full(network.n_segments, np.inf)
        kernels.cheapest_to_any(
            planner._searched, np.array([origin]), np.zeros(1), np.array([goal]),
            np.zeros(1), planner._landmarks, distance, np.full(network.n_segments, -1),
        )  # fmt: skip
        total += int(np.isfinite(distance).sum())
    return total


@pytest.mark.parametrize("shift", [0.0, -0.3])
def test_borrowed_landmarks_scale_to_a_lower_bound_and_keep_every_route(city, shift):
    """A planner without landmarks that borrows another's (costs that differ turn by turn, as a user's
    weights differ from the population's) bounds its searches by α times the lender's bounds (shifted by the
    two reweighting potentials when costs have both signs), α the largest with c ≥ α·c' on every turn: its
    routes and cheapest pairs stay the brute-force minima, and it searches less than with no landmarks; with
    landmarks of its own, built later, less still. A planner with a turn that earns where the lender's costs
    is refused."""
    network, base = city
    rng = np.random.default_rng(11)
    lent = base + shift * rng.random(base.shape[0]) * (base > 1.0)  # some negative when shifted
    cost = 0.8 * lent + rng.exponential(0.3, base.shape[0])  # ≥ 0.8 × the lender's, turn by turn
    lender = RoutePlanner(network, lent, landmarks=8)
    planner = RoutePlanner(network, cost, landmarks=0)
    assert planner.n_landmarks == 0
    alpha = planner.borrow_landmarks(lender)
    assert alpha >= 0.8 and (cost - alpha * lent >= -1e-12).all()
    assert (cost - alpha * (1 + 1e-6) * lent < 0).any()  # the largest such α
    assert planner.n_landmarks == 8 and planner.nbytes < lender.nbytes  # the distances are the lender's
    assert planner.borrow_landmarks(lender) == alpha  # once per lender
    distances = all_pairs_costs(network, cost)
    for origin, goal in rng.integers(0, network.n_segments, (40, 2)):
        if not np.isfinite(distances[origin, goal]):
            continue
        route = planner.route(int(origin), int(goal))
        assert route.cost == pytest.approx(distances[origin, goal], rel=1e-9, abs=1e-9)
    check_cheapest_pairs(network, planner, distances, rng, 40)
    # It searches less: segments reached on the way, guided against unguided, over the same pairs.
    plain = RoutePlanner(network, cost, landmarks=0)
    reached = {"guided": settled(planner), "plain": settled(plain)}
    assert reached["guided"] < 0.8 * reached["plain"]
    # Landmarks of its own, built later in place of the borrowed ones: the same minima, less search still,
    # and a lender offered afterwards changes nothing.
    planner.build_landmarks(8)
    assert planner.n_landmarks == 8 and planner._landmarks[2] == 1.0 and planner.nbytes >= lender.nbytes
    assert planner.borrow_landmarks(lender) == 1.0 and planner._landmarks[0] is not lender._landmarks[0]
    for origin, goal in rng.integers(0, network.n_segments, (40, 2)):
        if np.isfinite(distances[origin, goal]):
            route = planner.route(int(origin), int(goal))
            assert route.cost == pytest.approx(distances[origin, goal], rel=1e-9, abs=1e-9)
    check_cheapest_pairs(network, planner, distances, rng, 40)
    assert settled(planner) < reached["guided"]
    # A turn that earns here where the lender's costs: no positive α, nothing borrowed.
    earning = cost.copy()
    earning[np.argmax(lent > 0)] = -0.1
    refused = RoutePlanner(network, earning, landmarks=0)
    assert refused.borrow_landmarks(lender) == 0.0 and refused.n_landmarks == 0


@pytest.mark.parametrize("signed", [False, True])
@pytest.mark.parametrize("landmarks", ["own", "none", "borrowed"])
def test_tree_sums_add_values_along_each_cheapest_route(city, signed, landmarks):
    """One one-to-all search gives, for every segment, the sum over the cheapest route to it — the same as
    routing to each goal one by one (also under costs that need reweighting), and the same as the search
    towards a few targets, guided by its own landmarks, borrowed ones or none."""
    network, cost = city
    cost = cost - 0.05 if signed else cost
    planner = RoutePlanner(network, cost, landmarks=12 if landmarks == "own" else 0)
    if landmarks == "borrowed":
        assert planner.borrow_landmarks(RoutePlanner(network, 0.8 * cost)) > 0.0
    rng = np.random.default_rng(9)
    values = np.column_stack([network.length_m, rng.random(network.n_segments)])
    origin = int(rng.integers(network.n_segments))
    sums = planner.tree_sums(origin, values)
    assert sums.shape == (network.n_segments, 2) and (sums[origin] == 0).all()
    goals = rng.choice(network.n_segments, 40, replace=False)
    for goal in goals:
        route = planner.route(origin, int(goal))
        np.testing.assert_allclose(sums[goal], values[route.segments[1:]].sum(axis=0), rtol=1e-9)
    # The same from a search that stops at the last of a few targets.
    np.testing.assert_allclose(planner.sums_to(origin, goals[:5], values), sums[goals[:5]], rtol=1e-9)
    np.testing.assert_allclose(planner.sums_to(origin, np.array([origin]), values), 0.0)
    # And the cheapest route to one of them from that same search: the A* route's.
    for goal in goals[:5]:
        found, route = planner.sums_and_route(origin, goals[:5], values, int(goal))
        np.testing.assert_allclose(found, sums[goals[:5]], rtol=1e-9)
        assert route is not None
        expected = planner.route(origin, int(goal))
        assert route.cost == pytest.approx(expected.cost) and route.segments[0] == origin
        assert route.segments[-1] == goal and np.array_equal(route.segments, expected.segments)
    assert planner.sums_and_route(origin, goals[:5], values, None)[1] is None
    # Many targets, repeated ones and the origin among them: each row is its own target's.
    many = np.concatenate([goals[:12], goals[:3], [origin]])
    np.testing.assert_allclose(planner.sums_to(origin, many, values), sums[many], rtol=1e-9)
    with pytest.raises(ValueError, match="not among the targets"):
        planner.sums_and_route(origin, goals[:5], values, int(goals[6]))


def test_the_search_towards_targets_settles_fewer_segments_with_landmarks(city):
    """The guided search reaches the same targets as Dijkstra's out to the farthest of them while settling a
    fraction of the segments (what a live update's ETAs cost)."""
    network, cost = city
    guided, plain = RoutePlanner(network, cost), RoutePlanner(network, cost, landmarks=0)
    rng = np.random.default_rng(4)
    m = network.n_segments
    values = np.ones((m, 1))
    ratios = []
    for _ in range(20):
        origin, targets = int(rng.integers(m)), rng.choice(m, 5, replace=False).astype(np.int64)
        settled = []
        for planner in (guided, plain):
            out, back = np.full((5, 1), np.nan), np.full(m, -1, dtype=np.int64)
            graph, landmarks = planner._searched, planner._landmarks
            sources = network.turn_sources
            settled.append(kernels.sums_to_targets(graph, sources, origin, targets, values, out, back, landmarks))
            np.testing.assert_allclose(out, guided.sums_to(origin, targets, values))
        ratios.append(settled[0] / settled[1])
    assert max(ratios) <= 1.0 and np.median(ratios) < 0.6


def test_the_compiled_one_to_all_search_gives_scipys_distances(city):
    """``kernels.one_to_all`` (the landmarks' searches, without the interpreter lock) against SciPy's Dijkstra,
    zero-cost turns and segments out of reach included."""
    network, cost = city
    cost = cost.copy()
    cost[::7] = 0.0
    m = network.n_segments
    graph = sp.csr_matrix((np.maximum(cost, 1e-300), network.turn_targets, network.turn_offsets), shape=(m, m))
    cut = cost.copy()
    out = np.empty(m)
    for source in np.random.default_rng(6).integers(0, m, 10):
        kernels.one_to_all(kernels.Sparse(network.turn_offsets, network.turn_targets, cost), int(source), out)
        np.testing.assert_allclose(out, dijkstra(graph, directed=True, indices=source), rtol=1e-12, atol=1e-200)
    # A segment nothing enters any more is out of reach (+inf), as SciPy says.
    entering = network.turn_targets == network.turn_targets[0]
    targets = network.turn_targets.copy()
    targets[entering] = network.turn_sources[entering]  # each of those turns now loops back instead
    cut_graph = sp.csr_matrix((np.maximum(cut, 1e-300), targets, network.turn_offsets), shape=(m, m))
    lonely = int(network.turn_targets[0])
    source = (lonely + 1) % m
    kernels.one_to_all(kernels.Sparse(network.turn_offsets, targets, cut), source, out)
    expected = dijkstra(cut_graph, directed=True, indices=source)
    assert np.isinf(out[lonely]) and np.isinf(expected[lonely])
    np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-200)
