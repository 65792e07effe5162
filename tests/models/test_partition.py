import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from models import kernels
from models.errors import DivergentRewardError
from models.maxent.destinations import DestinationTracker
from models.maxent.inference import (
    destination_log_posterior,
    expected_features,
    path_log_probability,
    segment_visits,
    stop_log_probability,
    turn_log_probabilities,
    turn_visits,
)
from models.maxent.partition import PartitionSolver, TurnGraphOrdering
from models.network.features import turn_features
from models.network.synthetic import synthetic_city
from tests.models.brute import enumerate_paths
from tests.models.tiny import network_from_links, two_way

# A square A-B-C-D with a one-way side C→D and a one-way diagonal B→D: 8 segments, out-degree 1 to 3.
SQUARE = {"A": (0.0, 0.0), "B": (100.0, 0.0), "C": (100.0, 100.0), "D": (0.0, 100.0)}
LINKS = [
    *two_way("A", "B", way=1),
    *two_way("B", "C", way=2),
    ("C", "D", {"way": 3, "oneway": True}),
    *two_way("D", "A", way=4),
    ("B", "D", {"way": 5, "oneway": True}),
]


@pytest.fixture(scope="module")
def square():
    network, _, _ = network_from_links(SQUARE, LINKS)
    assert network.n_segments == 8
    rng = np.random.default_rng(4)
    rewards = np.log(rng.uniform(0.01, 0.08, network.n_turns))
    solver = PartitionSolver(TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets), rewards)
    brute = {o: enumerate_paths(network, rewards, o, floor=1e-22) for o in range(network.n_segments)}
    return network, rewards, solver, brute


def brute_z(enumerated, goal):
    ends = np.array([p[-1] == goal for p in enumerated.paths])
    return enumerated.weights[ends].sum()


def test_partition_function_matches_enumeration(square):
    network, _, solver, brute = square
    m = network.n_segments
    for origin in range(m):
        expected = np.array([brute_z(brute[origin], g) for g in range(m)])
        assert brute[origin].omitted_bound < 1e-11 * expected.min()  # truncation is far below the tolerance
        np.testing.assert_allclose(np.exp(solver.log_z_from(origin)), expected, rtol=1e-9)
    for goal in range(m):
        expected = np.array([brute_z(brute[o], goal) for o in range(m)])
        np.testing.assert_allclose(np.exp(solver.log_z_to(goal)), expected, rtol=1e-9)


def test_turn_probabilities_match_enumeration_and_sum_to_one(square):
    network, rewards, solver, brute = square
    for goal in range(network.n_segments):
        log_z_to = solver.log_z_to(goal)
        probability = np.exp(turn_log_probabilities(rewards, network.turn_sources, network.turn_targets, log_z_to))
        for s in range(network.n_segments):
            span = slice(network.turn_offsets[s], network.turn_offsets[s + 1])
            total = probability[span].sum()
            stop = np.exp(stop_log_probability(log_z_to, goal)) if s == goal else 0.0
            assert total + stop == pytest.approx(1.0, abs=1e-12)
            # Brute force: share of the weight of paths s→goal whose first turn is j.
            enumerated = brute[s]
            z = brute_z(enumerated, goal)
            for j in range(span.start, span.stop):
                first = sum(
                    w
                    for p, t, w in zip(enumerated.paths, enumerated.turns, enumerated.weights, strict=True)
                    if p[-1] == goal and t and t[0] == j
                )
                assert probability[j] == pytest.approx(first / z, rel=1e-9, abs=1e-15)


def test_path_probability_densities_and_expected_features(square):
    network, rewards, solver, brute = square
    features = turn_features(network).values
    for origin, goal in [(0, 5), (2, 2), (7, 1)]:
        log_z_to = solver.log_z_to(goal)
        log_z_from = solver.log_z_from(origin)
        enumerated = brute[origin]
        ends = [i for i, p in enumerate(enumerated.paths) if p[-1] == goal]
        z = enumerated.weights[ends].sum()
        assert log_z_to[origin] == pytest.approx(np.log(z), abs=1e-9)
        # Every enumerated path's probability.
        for i in ends[:50]:
            log_p = path_log_probability(rewards, np.array(enumerated.turns[i], dtype=np.int64), log_z_to[origin])
            assert np.exp(log_p) == pytest.approx(enumerated.weights[i] / z, rel=1e-9)
        # Expected visits of segments and turns, and expected features.
        visits = np.zeros(network.n_segments)
        turn_counts = np.zeros(network.n_turns)
        for i in ends:
            np.add.at(visits, list(enumerated.paths[i]), enumerated.weights[i] / z)
            np.add.at(turn_counts, list(enumerated.turns[i]), enumerated.weights[i] / z)
        np.testing.assert_allclose(segment_visits(log_z_from, log_z_to, origin), visits, rtol=1e-9, atol=1e-15)
        counts = turn_visits(rewards, network.turn_sources, network.turn_targets, log_z_from, log_z_to, origin)
        np.testing.assert_allclose(counts, turn_counts, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(expected_features(counts, features), turn_counts @ features, rtol=1e-9)
        assert visits[origin] >= 1.0 and visits[goal] >= 1.0


def test_destination_posterior_matches_enumeration(square):
    network, _rewards, solver, brute = square
    rng = np.random.default_rng(9)
    prior = rng.dirichlet(np.ones(network.n_segments))
    origin = 0
    enumerated = brute[origin]
    prefix = next(p for p in enumerated.paths if len(p) == 3)  # a trip seen for two turns
    current = prefix[-1]
    posterior = np.exp(destination_log_posterior(np.log(prior), solver.log_z_from(origin), solver.log_z_from(current)))
    expected = np.zeros(network.n_segments)
    for g in range(network.n_segments):
        z_og = brute_z(enumerated, g)
        with_prefix = sum(
            w for p, w in zip(enumerated.paths, enumerated.weights, strict=True) if p[:3] == prefix and p[-1] == g
        )
        expected[g] = prior[g] * with_prefix / z_og
    expected /= expected.sum()
    np.testing.assert_allclose(posterior, expected, rtol=1e-9)
    assert posterior.sum() == pytest.approx(1.0, abs=1e-12)


def test_the_next_turn_marginal_over_destinations_matches_enumeration(square):
    """P(next segment | trip so far) = Σ_g P(g | trip) P(next | here, g): counted over every enumerated path
    that extends the prefix, each weighing P(g) exp(r(ζ)) / Z(o→g); the prefix's own end is the trip ending."""
    network, rewards, solver, brute = square
    rng = np.random.default_rng(11)
    prior = rng.dirichlet(np.ones(network.n_segments))
    origin = 0
    enumerated = brute[origin]
    z_origin = {g: brute_z(enumerated, g) for g in range(network.n_segments)}
    tracker = DestinationTracker(solver, prior, origin)
    for prefix in [p for p in enumerated.paths if len(p) in (1, 2, 3)][:12]:
        current, start = prefix[-1], network.turn_offsets[prefix[-1]]
        targets = network.turn_targets[start : network.turn_offsets[current + 1]].astype(np.int64)
        weight = {int(t): 0.0 for t in targets}
        ends = 0.0
        for path, w in zip(enumerated.paths, enumerated.weights, strict=True):
            if path[: len(prefix)] != prefix:
                continue
            share = prior[path[-1]] * w / z_origin[path[-1]]
            if len(path) == len(prefix):
                ends += share
            else:
                weight[path[len(prefix)]] += share
        total = ends + sum(weight.values())
        turns, stop = tracker.next_turns(current, targets, rewards[start : start + targets.shape[0]])
        np.testing.assert_allclose(turns, [weight[int(t)] / total for t in targets], rtol=1e-8)
        assert stop == pytest.approx(ends / total, rel=1e-8)
        assert turns.sum() + stop == pytest.approx(1.0, abs=1e-12)


def spectral_radius(network, rewards):
    a = sp.csr_matrix((np.exp(rewards), network.turn_targets, network.turn_offsets), shape=(network.n_segments,) * 2)
    return float(np.max(np.abs(np.linalg.eigvals(a.toarray()))))


def test_divergence_is_detected_exactly_at_spectral_radius_one(square):
    network, rewards, _, _ = square
    ordering = TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets)
    rho = spectral_radius(network, rewards)
    below = rewards + np.log(0.99 / rho)
    PartitionSolver(ordering, below)  # converges
    for factor in (1.01, 1.5, 40.0):
        with pytest.raises(DivergentRewardError, match=r"infinite|overflow"):
            PartitionSolver(ordering, rewards + np.log(factor / rho))
    with pytest.raises(DivergentRewardError):
        PartitionSolver(ordering, np.full(network.n_turns, 800.0))
    with pytest.raises(ValueError, match="finite"):
        PartitionSolver(ordering, np.full(network.n_turns, np.nan))


def test_the_vectorised_logarithm_is_within_one_ulp_of_numpys():
    rng = np.random.default_rng(3)
    edges = np.array([1.0, 2.0, 0.5, np.sqrt(2.0), np.sqrt(0.5), 1e-280, 1e280, np.finfo(float).tiny, 3.0, 1e300])
    values = np.concatenate(
        [
            np.exp(rng.uniform(-700.0, 700.0, 200_000)),  # every binary exponent a partition function can have
            rng.uniform(0.5, 2.0, 100_000),  # around the reduction's interval [√2/2, √2)
            1.0 + rng.uniform(-1e-9, 1e-9, 1000),  # log near 0: relative accuracy where cancellation threatens
            np.nextafter(edges, 0.0),
            edges,
            np.nextafter(edges, np.inf),
            [np.finfo(float).max],
        ]
    )
    out = np.empty_like(values)
    kernels.log_positive(values, out)
    expected = np.log(values)
    ulps = np.abs(out - expected) / np.spacing(np.maximum(np.abs(expected), np.finfo(float).tiny))
    assert ulps.max() <= 1.0
    assert np.mean(ulps > 0.5) < 0.05  # mostly correctly rounded
    assert out[np.flatnonzero(values == 1.0)[0]] == 0.0
    again = values.copy()
    kernels.log_positive(again, again)  # in place, as log Z(o→·) uses it
    np.testing.assert_array_equal(again, out)


def test_long_paths_stay_exact_in_log_space():
    # A one-way ring of n segments, reward -c per turn: Z(s→t) = exp(-c d) / (1 - exp(-c n)), d = hops s→t.
    n, c = 1500, 1.0
    angle = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    radius = 1500 * 30.0 / (2 * np.pi)
    nodes = {f"n{i}": (radius * np.cos(a), radius * np.sin(a)) for i, a in enumerate(angle)}
    links = [(f"n{i}", f"n{(i + 1) % n}", {"way": 1, "oneway": True}) for i in range(n)]
    network, _, _ = network_from_links(nodes, links)
    solver = PartitionSolver(
        TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets), np.full(network.n_turns, -c)
    )
    goal = 0
    hops = (goal - np.arange(n)) % n
    expected = -c * hops - np.log1p(-np.exp(-c * n))
    log_z = solver.log_z_to(goal)
    assert np.all(np.isfinite(log_z)) and log_z.min() < -1400  # far beyond the range of doubles
    np.testing.assert_allclose(log_z, expected, rtol=1e-12, atol=1e-9)
    hops_from = (np.arange(n) - 7) % n
    np.testing.assert_allclose(solver.log_z_from(7), -c * hops_from - np.log1p(-np.exp(-c * n)), atol=1e-9)
    assert solver.z_from(7) is None  # the linear domain says it cannot, instead of answering 0
    # One entry: exact near (the linear product) and far (the log domain takes over).
    for origin in (1, 3, 700, 1499):
        assert solver.log_z_between(origin, goal) == pytest.approx(expected[origin], rel=1e-12, abs=1e-9)


def test_agrees_with_a_direct_sparse_solve_on_a_city():
    network, _ = synthetic_city(600, np.random.default_rng(2))
    features = turn_features(network)
    theta = np.zeros(len(features.names))
    theta[features.names.index("constant")] = -1.2
    theta[features.names.index("time_min")] = -1.0
    theta[features.names.index("turn_u")] = -2.0
    rewards = features.values @ theta
    solver = PartitionSolver(TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets), rewards)
    m = network.n_segments
    a = sp.csr_matrix((np.exp(rewards), network.turn_targets, network.turn_offsets), shape=(m, m))
    direct = spla.splu((sp.identity(m) - a).tocsc())
    for segment in (0, m // 2, m - 1):
        unit = np.zeros(m)
        unit[segment] = 1.0
        np.testing.assert_allclose(solver.log_z_to(segment), np.log(direct.solve(unit)), atol=1e-10)
        np.testing.assert_allclose(solver.log_z_from(segment), np.log(direct.solve(unit, trans="T")), atol=1e-10)
        np.testing.assert_allclose(solver.z_from(segment), direct.solve(unit, trans="T"), rtol=1e-10)
        # Single entries Z(o→g) from two sparse triangles, as the dense row has them.
        row = np.log(direct.solve(unit))
        for origin in np.random.default_rng(segment).integers(0, m, 25):
            assert solver.log_z_between(int(origin), segment) == pytest.approx(row[origin], abs=1e-10)
    many = np.zeros((m, 5))
    many[np.arange(5) * 7, np.arange(5)] = 1.0
    np.testing.assert_allclose(solver.solve(many, transpose=True), direct.solve(many, trans="T"), rtol=1e-10)
    np.testing.assert_allclose(solver.solve(many), direct.solve(many), rtol=1e-10)


@pytest.mark.parametrize("seed", [0, 1])
def test_numeric_factorisation_on_the_fixed_pattern_equals_superlu(seed):
    """The factors computed on the pattern found once equal SuperLU's factors of the same permuted matrix,
    for rewards far from the reference the pattern was found with (and a self-loop-free city of any θ)."""
    network, _ = synthetic_city(900, np.random.default_rng(seed))
    ordering = TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets)
    rng = np.random.default_rng(seed + 10)
    rewards = np.log(rng.uniform(0.001, 0.3, network.n_turns))
    solver = PartitionSolver(ordering, rewards)
    m = network.n_segments
    permuted = sp.csc_matrix((ordering.matrix_data(rewards), ordering.indices, ordering.indptr), shape=(m, m))
    factor = spla.splu(permuted, permc_spec="NATURAL", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    assert np.array_equal(factor.perm_r, np.arange(m))
    lower, upper = solver._lower_by_col, solver._upper_by_row
    ours_l = sp.csc_matrix((-lower.weight, lower.indices, lower.indptr), (m, m))
    upper_rows = sp.csr_matrix((-upper.weight, upper.indices, upper.indptr), (m, m))
    ours_u = upper_rows + sp.diags(1.0 / upper.inv_diag)
    assert np.array_equal(lower.inv_diag, np.ones(m))
    assert abs(ours_l + sp.identity(m) - factor.L).max() < 1e-12
    assert abs(ours_u - factor.U).max() < 1e-12
    # The log domain's copies (by the other orientation) hold the same entries.
    log_lower_by_col, log_upper_by_col, log_lower_by_row, log_upper_by_row = solver._log_factors
    for (indptr, indices, log_weight, _), expected, layout in (
        (log_lower_by_col, -ours_l, sp.csc_matrix),
        (log_lower_by_row, -ours_l, sp.csr_matrix),
        (log_upper_by_col, -upper_rows, sp.csc_matrix),
        (log_upper_by_row, -upper_rows, sp.csr_matrix),
    ):
        assert abs(layout((np.exp(log_weight), indices, indptr), (m, m)) - expected).max() < 1e-15


def test_the_compiled_elimination_and_superlu_give_the_same_partition_functions(monkeypatch):
    """Big factors go to SuperLU (``SUPERNODAL_FLOPS``), small ones to the compiled loop: the same answers,
    with weights small enough that some fill underflows (SuperLU then drops entries the pattern keeps)."""
    from models.maxent import partition

    network, _ = synthetic_city(900, np.random.default_rng(5))
    ordering = TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets)
    rewards = np.log(np.random.default_rng(6).uniform(1e-4, 0.2, network.n_turns))
    compiled = PartitionSolver(ordering, rewards)
    monkeypatch.setattr(partition, "SUPERNODAL_FLOPS", -1)
    supernodal = PartitionSolver(ordering, rewards)
    for segment in (0, 17, network.n_segments - 1):
        np.testing.assert_allclose(supernodal.log_z_from(segment), compiled.log_z_from(segment), atol=1e-10)
        np.testing.assert_allclose(supernodal.log_z_to(segment), compiled.log_z_to(segment), atol=1e-10)
    with pytest.raises(DivergentRewardError):
        PartitionSolver(ordering, rewards + 50.0)


def test_a_single_partition_function_is_minus_infinity_where_no_path_leads():
    """Z(o→g) of a one-way street: e^(−c·hops) ahead (the linear product), −inf behind (no path: the log
    domain says so rather than a 0 from the product)."""
    nodes = {f"n{i}": (30.0 * i, 0.0) for i in range(6)}
    links = [(f"n{i}", f"n{i + 1}", {"way": 1, "oneway": True}) for i in range(5)]
    network, _, _ = network_from_links(nodes, links)
    solver = PartitionSolver(
        TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets), np.full(network.n_turns, -0.5)
    )
    pairs = [(o, g) for o in range(network.n_segments) for g in range(network.n_segments)]
    for origin, goal in pairs:
        expected = float(solver.log_z_to(goal)[origin])
        found = solver.log_z_between(origin, goal)
        assert found == pytest.approx(expected, abs=1e-12) or (found == expected == -np.inf)
    unreachable = sum(solver.log_z_between(o, g) == -np.inf for o, g in pairs)
    assert 0 < unreachable < len(pairs)


def test_the_next_turns_linear_solve_and_its_log_domain_fallback_agree(square):
    network, rewards, solver, _ = square
    prior = np.random.default_rng(12).dirichlet(np.ones(network.n_segments))
    linear = DestinationTracker(solver, prior, 0)
    assert linear.z_from_origin is not None  # this graph stays in the linear range
    logged = DestinationTracker(solver, prior, 0)
    logged._log_z_from_origin, logged.z_from_origin = np.log(linear.z_from_origin), None  # as for a far origin
    for current in range(network.n_segments):
        start, end = network.turn_offsets[current], network.turn_offsets[current + 1]
        targets = network.turn_targets[start:end].astype(np.int64)
        a, stop_a = linear.next_turns(current, targets, rewards[start:end])
        b, stop_b = logged.next_turns(current, targets, rewards[start:end])
        np.testing.assert_allclose(a, b, rtol=1e-10)
        assert stop_a == pytest.approx(stop_b, rel=1e-10)


@pytest.mark.parametrize("transpose", [False, True])
def test_the_two_thread_backward_solve_gives_the_one_thread_answer(monkeypatch, transpose):
    """Large networks split the dense backward triangle over two threads along the elimination tree: the same
    solution, for one right-hand side and for several."""
    from models.maxent import partition

    network, _ = synthetic_city(900, np.random.default_rng(4))
    ordering = TurnGraphOrdering.for_turns(network.turn_offsets, network.turn_targets)
    rewards = np.log(np.random.default_rng(5).uniform(0.01, 0.3, network.n_turns))
    assert ordering.pattern.two_thread_split is not None
    one = PartitionSolver(ordering, rewards)
    monkeypatch.setattr(partition, "PARALLEL_MIN_SEGMENTS", 0)
    two = PartitionSolver(ordering, rewards)
    assert one._split is None and two._split is not None
    rhs = np.random.default_rng(6).uniform(0.0, 1.0, (network.n_segments, 3))
    for b in (rhs[:, 0], rhs):
        np.testing.assert_allclose(two.solve(b, transpose=transpose), one.solve(b, transpose=transpose), rtol=1e-12)
