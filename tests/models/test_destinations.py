import numpy as np
import pytest

from models import kernels
from models.evaluation.drivers import planted_drivers, sample_maxent_path, sample_od_pairs
from models.maxent.destinations import (
    DestinationTracker,
    PopulationPrior,
    PriorChoice,
    SegmentIndex,
    TripEnds,
    TripLengthPrior,
    choose_bandwidth,
    destination_prior,
    held_out_ends,
    kernel_density,
    places,
    point_estimate,
)
from models.maxent.graph import TurnGraph
from models.maxent.inference import destination_log_posterior
from models.network.features import turn_features
from models.network.synthetic import synthetic_city


@pytest.fixture(scope="module")
def world():
    network, _ = synthetic_city(3000, np.random.default_rng(50))
    graph = TurnGraph(network, turn_features(network))
    population, _, _ = planted_drivers(graph, 1, 1, np.random.default_rng(51))
    return graph, population, SegmentIndex(network)


def test_prior_mixes_user_population_and_open_world(world):
    graph, _, index = world
    network = graph.network
    user_ends = np.array([10, 10, 10, 200])
    population_ends = np.arange(0, network.n_segments, 37)
    prior = destination_prior(network, index, user_ends, population_ends, open_world=0.05)
    assert prior.shape == (network.n_segments,)
    assert np.all(prior > 0) and prior.sum() == pytest.approx(1.0)
    # The user's favourite end is far likelier than an average segment.
    assert prior[10] > 20 * np.median(prior)
    # The open world keeps at least its share everywhere.
    np.testing.assert_array_less(0.05 * network.length_m / network.length_m.sum() * (1 - 1e-9), prior)
    # A new user (no trips) gets the population's smoothed ends.
    newcomer = destination_prior(network, index, np.array([], dtype=np.int64), population_ends, open_world=0.0)
    np.testing.assert_allclose(newcomer, kernel_density(index, population_ends))
    # The user's own ends weigh n / (n + k): k = ∞ is everyone's alone, a small k is mostly the user's.
    alone = destination_prior(network, index, user_ends, population_ends, open_world=0.0, user_trust_trips=np.inf)
    np.testing.assert_allclose(alone, newcomer)
    trust = 4 / 99  # the user's 4 ends weigh 4 / (4 + 4/99) = 0.99
    mostly = destination_prior(network, index, user_ends, population_ends, open_world=0.0, user_trust_trips=trust)
    np.testing.assert_allclose(mostly, 0.99 * kernel_density(index, user_ends) + 0.01 * newcomer)
    with pytest.raises(ValueError, match="positive"):
        destination_prior(network, index, user_ends, population_ends, user_trust_trips=0.0)


def test_tracker_caches_origin_and_solves_once_per_new_segment(world):
    """One solve for the origin, one per new current segment, whichever form is asked; the linear-domain
    ratio (what a live update computes) is the log-domain posterior's exponential."""
    graph, population, _ = world
    solver = graph.solver(population)
    calls = []
    log_z_from, z_from = solver.log_z_from, solver.z_from

    def counting(solve):
        def counted(segment):
            calls.append(segment)
            return solve(segment)

        return counted

    solver.log_z_from, solver.z_from = counting(log_z_from), counting(z_from)
    prior = np.random.default_rng(2).dirichlet(np.full(graph.network.n_segments, 0.5))
    tracker = DestinationTracker(solver, prior, origin=5)
    assert calls == [5]
    first = tracker.update(9)
    tracker.update(9)
    assert calls == [5, 9]
    expected = destination_log_posterior(np.log(prior), log_z_from(5), log_z_from(9))
    np.testing.assert_allclose(first, expected)
    assert np.exp(first).sum() == pytest.approx(1.0)
    np.testing.assert_allclose(tracker.probability(9), np.exp(expected), rtol=1e-9, atol=1e-300)
    assert calls == [5, 9]  # from the log form already there
    np.testing.assert_allclose(tracker.probability(12), np.exp(tracker.update(12)), rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(
        tracker.probability(12), np.exp(destination_log_posterior(np.log(prior), log_z_from(5), log_z_from(12))),
        rtol=1e-9, atol=1e-300,
    )  # fmt: skip
    np.testing.assert_allclose(
        tracker.probability(5), np.exp(destination_log_posterior(np.log(prior), *[log_z_from(5)] * 2))
    )


def test_posterior_converges_to_the_true_destination(world):
    graph, population, index = world
    network = graph.network
    solver = graph.solver(population)
    rewards = graph.rewards(population)
    rng = np.random.default_rng(52)
    prior = np.full(network.n_segments, 1.0 / network.n_segments)
    early, late, hits = [], [], 0
    pairs = sample_od_pairs(network, 30, rng, min_distance_m=1500.0)
    for origin, goal in pairs:
        path = sample_maxent_path(graph, solver, rewards, int(origin), int(goal), rng)
        tracker = DestinationTracker(solver, prior, int(origin))
        near_goal = index.tree.query_ball_point(index.xy[goal], r=300.0)
        posteriors = {}
        for fraction in (0.1, 0.9):
            current = int(path[int(fraction * (len(path) - 1))])
            posteriors[fraction] = np.exp(tracker.update(current))
        early.append(posteriors[0.1][near_goal].sum())
        late.append(posteriors[0.9][near_goal].sum())
        top3 = places(index, posteriors[0.9], 3)
        hits += int(any(goal in place.segments for place in top3))
    assert np.mean(late) > 3 * np.mean(early)
    assert hits >= 0.7 * len(pairs), hits


def test_places_merge_nearby_segments(world):
    _, _, index = world
    m = index.xy.shape[0]
    probability = np.random.default_rng(3).dirichlet(np.ones(m))
    found = places(index, probability, 5)
    assert len(found) == 5
    assert [p.probability for p in found] == sorted((p.probability for p in found), reverse=True)
    union = np.concatenate([p.segments for p in found])
    assert len(np.unique(union)) == len(union)  # disjoint
    for place in found:
        assert place.probability == pytest.approx(probability[place.segments].sum())
        assert place.segment in place.segments
        radius = np.linalg.norm(index.xy[place.segments] - index.xy[place.segment], axis=1)
        assert radius.max() <= 250.0 + 1e-6
    with pytest.raises(ValueError):
        places(index, probability, 0)


def test_trip_length_prior_favours_the_distances_trips_went(world):
    graph, _, index = world
    network = graph.network
    rng = np.random.default_rng(4)
    origins = rng.integers(0, network.n_segments, 400)
    distance = np.hypot(*(index.xy[:, None, :] - index.xy[None, origins, :]).transpose(2, 0, 1))
    # Every training trip went to a segment 900–1100 m from its origin.
    ends = np.array([np.flatnonzero((d > 900) & (d < 1100))[0] for d in distance.T])
    length = TripLengthPrior(index, origins, ends)
    origin = int(origins[0])
    weights = length.weights(origin)
    away = np.hypot(*(index.xy - index.xy[origin]).T)
    assert weights[(away > 950) & (away < 1050)].min() > 5 * weights[(away > 2500) & (away < 3000)].max()
    prior = length.apply(np.full(network.n_segments, 1.0 / network.n_segments), origin)
    assert prior.sum() == pytest.approx(1.0) and prior.min() > 0.0
    # The compiled product is P(g) · h(|o − g|), normalised, for any prior.
    some = rng.dirichlet(np.ones(network.n_segments))
    np.testing.assert_allclose(length.apply(some, origin), some * weights / (some * weights).sum(), rtol=1e-12)


def test_a_population_prior_extended_by_new_trips_is_the_one_built_of_all(world):
    """A server follows a growing set of stored trips by adding the new trips' kernel mass and lengths:
    the same prior, to rounding, as building it of every trip, for any driver and origin."""
    graph, _, index = world
    network = graph.network
    rng = np.random.default_rng(8)
    origins, ends = rng.integers(0, network.n_segments, (2, 300))
    for choice in (PriorChoice(), PriorChoice(bandwidth_m=1000.0, user_trust_trips=1.0)):
        whole = PopulationPrior(network, index, origins, ends, choice)
        grown = PopulationPrior(network, index, origins[:0], ends[:0], choice)  # none at first: uniform
        np.testing.assert_allclose(grown.density, 1.0 / network.n_segments)
        for start, stop in ((0, 1), (1, 120), (120, 121), (121, 300)):
            grown = grown.extended(origins[start:stop], ends[start:stop])
        np.testing.assert_array_equal(grown.ends, ends)
        np.testing.assert_array_equal(grown.origins, origins)
        np.testing.assert_allclose(grown.density, whole.density, rtol=1e-12)
        np.testing.assert_array_equal(grown.length.density, whole.length.density)
        user = ends[:7]
        for origin in (int(origins[0]), int(ends[-1])):
            np.testing.assert_allclose(
                grown.for_trip(grown.for_user(user), origin), whole.for_trip(whole.for_user(user), origin), rtol=1e-10
            )
    # The prior extended is a new one: the one it came from is unchanged.
    before = PopulationPrior(network, index, origins[:10], ends[:10], PriorChoice())
    held = before.density.copy()
    before.extended(origins[10:], ends[10:])
    np.testing.assert_array_equal(before.density, held)
    assert before.ends.shape == (10,)


def test_bandwidth_is_chosen_by_held_out_ends(world):
    graph, _, index = world
    network = graph.network
    rng = np.random.default_rng(5)
    origins = rng.integers(0, network.n_segments, 1200)

    def chosen(ends):
        kept, held = held_out_ends(ends.shape[0])
        trips = TripEnds(origins, ends, [None] * ends.shape[0])
        best, scores = choose_bandwidth(network, index, trips.subset(kept), trips.subset(held))
        assert not scores or scores[best] == max(scores.values())
        return best

    # Ends all over the map: wide kernels predict better (enough of them that held-out noise cannot hide it)
    spread = rng.integers(0, network.n_segments, 1200)
    assert chosen(spread) > 250.0
    hubs = rng.choice(network.n_segments, 4, replace=False)
    clustered = rng.choice(hubs, 1200)  # a few places over and over: narrow kernels do
    assert chosen(clustered) == 250.0
    assert chosen(clustered[:5]) == 250.0


def _expected_distance(xy, probability, y):
    return float(probability @ np.hypot(xy[:, 0] - y[0], xy[:, 1] - y[1]))


@pytest.mark.parametrize("seed", range(6))
def test_the_heaviest_cells_holding_a_mass_are_a_sorts_prefix(seed):
    """``_heaviest_holding`` (the cells a best guess keeps) picks what a descending sort's shortest prefix
    reaching the target picks, without the sort: the same cells, as few, holding the mass."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 6000))
    weight = rng.random(n) ** rng.uniform(1.0, 12.0) + 1e-12  # from flat to heavy-tailed
    cells = rng.permutation(n).astype(np.int64)[: max(1, n - 3)]
    held = weight[cells]
    for share in (0.5, 0.9, 0.999, 1.0, 2.0):
        target = share * held.sum()
        kept = kernels.posterior._heaviest_holding(cells, weight, target)
        assert np.unique(kept).shape[0] == kept.shape[0] and set(kept.tolist()) <= set(cells.tolist())
        left = np.setdiff1d(cells, kept)
        # a prefix of the descending order: nothing left out is heavier than what is kept
        assert left.size == 0 or weight[left].max() <= weight[kept].min()
        # and the shortest one reaching the target (up to the rounding of a sum's order)
        total, lightest = weight[kept].sum(), weight[kept].min()
        if left.size:
            assert total >= target * (1 - 1e-12)
        assert total - lightest < target * (1 + 1e-12)
    assert kernels.posterior._heaviest_holding(cells[:0], weight, 1.0).shape == (0,)


def test_point_estimate_minimises_the_expected_distance():
    rng = np.random.default_rng(7)
    for _ in range(5):
        xy = rng.uniform(0, 1000, size=(40, 2))
        probability = rng.dirichlet(np.full(40, 0.3))
        y = point_estimate(xy, probability, mass=1.0, cell_m=0.0)
        # Brute force: no point of a fine grid around it, nor any of the points, does better.
        grid = y + np.stack(np.meshgrid(np.linspace(-50, 50, 41), np.linspace(-50, 50, 41)), -1).reshape(-1, 2)
        best = min(_expected_distance(xy, probability, g) for g in np.vstack([grid, xy]))
        assert _expected_distance(xy, probability, y) <= best + 1e-3 * best
        # Pooled into 100 m cells (the default) it is nearly as good.
        pooled = point_estimate(xy, probability, mass=1.0)
        assert _expected_distance(xy, probability, pooled) <= best * 1.02
    # A point mass is its own answer; a symmetric pair's answer lies between them.
    xy = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 500.0]])
    assert np.allclose(point_estimate(xy, np.array([0.0, 1.0, 0.0])), [100.0, 0.0])
    between = point_estimate(xy, np.array([0.5, 0.5, 0.0]))
    assert 0.0 <= between[0] <= 100.0 and abs(between[1]) < 1e-6
    # The median is robust where the mean is not: a far unlikely end barely moves it.
    assert np.allclose(point_estimate(xy, np.array([0.45, 0.45, 0.1])), between, atol=30.0)
    with pytest.raises(ValueError):
        point_estimate(xy, np.zeros(3))


def test_the_best_guess_is_closer_on_average_than_the_top_place(world):
    graph, population, index = world
    network = graph.network
    solver, rewards = graph.solver(population), graph.rewards(population)
    rng = np.random.default_rng(3)
    prior = destination_prior(network, index, np.zeros(0, dtype=np.int64), rng.integers(0, network.n_segments, 60))
    better = 0
    for origin, goal in sample_od_pairs(network, 10, rng, min_distance_m=1500.0):
        path = sample_maxent_path(graph, solver, rewards, int(origin), int(goal), rng)
        posterior = np.exp(DestinationTracker(solver, prior, int(origin)).update(int(path[len(path) // 3])))
        top = places(index, posterior, 1)[0]
        top_xy = index.to_xy(np.array([[top.lon, top.lat]]))[0]
        guess = point_estimate(index.xy, posterior)
        assert np.allclose(index.to_xy(index.to_lonlat(guess[None, :]))[0], guess, atol=1e-6)
        top_distance = _expected_distance(index.xy, posterior, top_xy)
        better += _expected_distance(index.xy, posterior, guess) <= top_distance + 1e-9
    assert better == 10


def test_places_are_the_greedy_walk_over_segments_sorted_by_probability():
    """The compiled places (a scan for each head, a grid for its neighbours) against the greedy walk they
    replaced — segments most probable first (ties: lower index), each unclaimed one claiming the unclaimed
    within the radius by a k-d tree query — on distributions with ties, zeros and clusters; precomputed cells
    pool as computed."""
    from scipy.spatial import cKDTree

    from models.maxent.destinations import SegmentIndex, cell_keys

    rng = np.random.default_rng(3)
    for m, k, radius in ((50, 5, 400.0), (400, 7, 250.0), (3000, 5, 250.0), (3000, 40, 90.0), (7, 9, 250.0)):
        xy = rng.normal(0, 1500, (m, 2))
        probability = rng.choice([0.0, 0.1, 0.25, 0.5], size=m) * rng.random(m).round(1)
        probability[rng.integers(m)] += 3.0  # a cluster's head
        index = SegmentIndex.__new__(SegmentIndex)
        index.xy, index.lonlat, index._grids = xy, xy / 1e5, {}
        tree, claimed, expected = cKDTree(xy), np.zeros(m, dtype=bool), []
        for top in sorted(range(m), key=lambda s: (-probability[s], s)):
            if len(expected) == k:
                break
            if claimed[top]:
                continue
            near = np.array(sorted(i for i in tree.query_ball_point(xy[top], r=radius) if not claimed[i]))
            claimed[near] = True
            expected.append((top, probability[near].sum(), near))
        found = places(index, probability, k, radius_m=radius)
        assert len(found) == len(expected) == min(k, len(found))
        by_head = {place.segment: place for place in found}
        for top, total, near in expected:
            place = by_head[top]
            np.testing.assert_array_equal(place.segments, near)
            assert place.probability == pytest.approx(total, abs=1e-12)
            if total > 0:
                np.testing.assert_allclose(
                    (place.lon, place.lat), probability[near] @ index.lonlat[near] / total, rtol=1e-12
                )
    xy = rng.normal(0, 2000, (300, 2))
    weights = rng.random(300)
    np.testing.assert_array_equal(point_estimate(xy, weights), point_estimate(xy, weights, cells=cell_keys(xy, 100.0)))


def test_the_compiled_posterior_and_pooled_median_agree_with_plain_numpy():
    """The compiled pieces of a live update against the numpy they replaced: the posterior's
    probabilities (unreachable goals and goals without prior mass get 0), the best guess with its mass cut
    (only points heavier than (1 − mass)·total / n are sorted: the same points are kept)."""
    from models import kernels
    from models.maxent.destinations import cell_keys
    from models.maxent.inference import destination_log_posterior

    rng = np.random.default_rng(11)
    m = 5000
    log_prior = np.log(rng.dirichlet(np.full(m, 0.2)))
    log_prior[:50] = -np.inf
    log_z_origin, log_z_current = rng.normal(0, 30, m), rng.normal(0, 30, m)
    log_z_current[50:90] = -np.inf
    out = np.empty(m)
    kernels.posterior_probability(log_prior, log_z_origin, log_z_current, out)
    np.testing.assert_allclose(
        out, np.exp(destination_log_posterior(log_prior, log_z_origin, log_z_current)), rtol=1e-9
    )
    assert out[:90].max() == 0.0 and out.sum() == pytest.approx(1.0)

    def reference(xy, probability, mass=0.999, tol_m=0.5, cell_m=100.0):
        key = cell_keys(xy, cell_m)
        pooled = np.bincount(key, weights=probability)
        used = np.nonzero(pooled > 0.0)[0]
        weight = pooled[used]
        points = np.column_stack([np.bincount(key, weights=probability * xy[:, k])[used] / weight for k in range(2)])
        order = np.argsort(-weight, kind="stable")
        keep = order[: int(np.searchsorted(np.cumsum(weight[order]), mass * probability.sum())) + 1]
        points, weight = points[keep], weight[keep] / weight[keep].sum()
        y = weight @ points
        for _ in range(200):
            pull = weight / np.maximum(np.hypot(points[:, 0] - y[0], points[:, 1] - y[1]), 1.0)
            moved = (pull @ points) / pull.sum()
            step = float(np.hypot(*(moved - y)))
            y = moved
            if step < tol_m:
                break
        return y

    for spread in (0.05, 1.0):
        xy = rng.normal(0, 3000, (m, 2))
        probability = rng.dirichlet(np.full(m, spread))
        for mass in (0.9, 0.999, 1.0):
            np.testing.assert_allclose(
                point_estimate(xy, probability, mass=mass), reference(xy, probability, mass), atol=1e-6
            )


def test_own_ends_count_where_drivers_return_to_their_places_and_not_where_they_do_not(world):
    """Drivers who end at three places of their own want their own ends weighed (a small ``user_trust_trips``);
    taxi-like drivers, whose ends fall anywhere, want everyone's (own ends at 80 trips' worth or ∞)."""
    from models.maxent.destinations import USER_TRUST_CANDIDATES, TripEnds, choose_user_trust

    graph, _, index = world
    network = graph.network
    rng = np.random.default_rng(52)
    m = network.n_segments
    users = [f"u{k}" for k in range(12)]
    places_of = {u: rng.choice(m, size=3, replace=False) for u in users}

    def trips(n, habitual):
        us = [users[i % len(users)] for i in range(n)]
        ends = np.array([rng.choice(places_of[u]) if habitual else rng.integers(m) for u in us], dtype=np.int64)
        return TripEnds(rng.integers(m, size=n).astype(np.int64), ends, us)

    for habitual, expected in ((True, lambda k: k <= 5.0), (False, lambda k: k >= 80.0)):
        train = trips(240, habitual)
        held = trips(60, habitual)
        chosen, scores = choose_user_trust(network, index, train, held)
        assert set(scores) == set(USER_TRUST_CANDIDATES) and scores[chosen] == max(scores.values())
        assert expected(chosen), (habitual, chosen, scores)
        # the served default (5 trips' worth) is far from everyone's alone, one way or the other
        assert (scores[5.0] > scores[np.inf] + 0.5) if habitual else (scores[5.0] < scores[np.inf] - 0.05)
    empty = np.zeros(0, dtype=np.int64)
    assert choose_user_trust(network, index, train, TripEnds(empty, empty, [])) == (5.0, {})
    # a bounded share of the held-out trips is scored: 10 of 60, evenly spaced
    _, few = choose_user_trust(network, index, train, held, max_held=10)
    _, first_ten = choose_user_trust(network, index, train, held.subset(np.arange(0, 60, 6)[:10]))
    assert set(few) == set(USER_TRUST_CANDIDATES) and len(few) == len(first_ten)


def test_kernel_density_is_the_gaussian_sum_over_ends_cut_at_three_bandwidths(world):
    """Against the sum written out: every end (repeats counted) adds exp(−d²/2h²) to each segment within 3h."""
    _, _, index = world
    rng = np.random.default_rng(61)
    ends = rng.integers(0, index.xy.shape[0], 700)
    ends[:50] = ends[0]  # a place many trips end at
    for bandwidth in (250.0, 1000.0):
        distance = np.hypot(*(index.xy[:, None, :] - index.xy[None, ends, :]).transpose(2, 0, 1))
        expected = np.where(distance <= 3.0 * bandwidth, np.exp(-0.5 * (distance / bandwidth) ** 2), 0.0).sum(axis=1)
        np.testing.assert_allclose(kernel_density(index, ends, bandwidth), expected / expected.sum(), rtol=1e-10)
