import numpy as np
import pytest

from models.errors import DivergentRewardError
from models.evaluation.drivers import Driver, planted_drivers, simulate_trips
from models.maxent.graph import TurnGraph
from models.maxent.hierarchy import fit_hierarchical, newton_from_prior, pooled_fisher
from models.maxent.learning import (
    MaxEntIRL,
    NotFittedError,
    check_margin,
    mean_log_likelihood,
    trip_data,
    trip_log_likelihoods,
)
from models.maxent.margin import MARGIN, margin_barrier, spectral_radius_bound
from models.network.features import turn_features
from models.network.synthetic import synthetic_city
from tests.models.brute import enumerate_paths
from tests.models.tiny import network_from_links, two_way


def cosine(a, b):
    return float(a @ b / np.linalg.norm(a) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def city_graph():
    network, _ = synthetic_city(2500, np.random.default_rng(30))
    return TurnGraph(network, turn_features(network))


@pytest.fixture(scope="module")
def planted(city_graph):
    rng = np.random.default_rng(31)
    population, _, _ = planted_drivers(city_graph, 1, 1, rng)
    trips = simulate_trips(city_graph, [Driver("u", "g", population)], 2000, rng)
    return population, trip_data(city_graph, [t.segments for t in trips])


def test_likelihood_matches_enumeration_on_a_tiny_graph():
    nodes = {"A": (0, 0), "B": (100, 0), "C": (100, 100), "D": (0, 100)}
    links = [
        *two_way("A", "B", way=1),
        *two_way("B", "C", way=2),
        ("C", "D", {"way": 3, "oneway": True}),
        *two_way("D", "A", way=4),
    ]
    network, _, seg = network_from_links(nodes, links)
    graph = TurnGraph(network, turn_features(network))
    theta = graph.theta_from({"constant": -2.5, "length_km": -3.0, "turn_u": -1.0})
    rewards = graph.rewards(theta)
    enumerated = enumerate_paths(network, rewards, seg["A", "B"], floor=1e-22)
    goal = seg["C", "D"]
    ends = [i for i, p in enumerate(enumerated.paths) if p[-1] == goal]
    z = enumerated.weights[ends].sum()
    chosen = [np.array(enumerated.paths[i]) for i in ends[:5]]
    loglik = trip_log_likelihoods(graph, theta, trip_data(graph, chosen))
    expected = np.log([enumerated.weights[i] / z for i in ends[:5]])
    np.testing.assert_allclose(loglik, expected, rtol=1e-9)


def test_gradient_is_observed_minus_expected_features(city_graph, planted):
    population, trips = planted
    subset = trips.subset(np.arange(60))
    theta = population * 0.8
    value, gradient = mean_log_likelihood(city_graph, theta, subset)
    eps = 1e-6
    for k in range(city_graph.n_features):
        step = np.zeros_like(theta)
        step[k] = eps
        numeric = (
            mean_log_likelihood(city_graph, theta + step, subset)[0]
            - mean_log_likelihood(city_graph, theta - step, subset)[0]
        ) / (2 * eps)
        assert gradient[k] == pytest.approx(numeric, rel=1e-5, abs=1e-7), city_graph.feature_names[k]
    assert np.isfinite(value)


def test_planted_weights_are_recovered(city_graph, planted):
    population, trips = planted
    model = MaxEntIRL(l2=20.0).fit(city_graph, trips)
    assert model.converged_
    assert cosine(model.theta_, population) >= 0.95
    # At the optimum the fitted weights explain the data at least as well as the truth.
    assert model.log_likelihood_ >= mean_log_likelihood(city_graph, population, trips)[0] - 1e-3
    assert model.score(city_graph, trips) == pytest.approx(model.log_likelihood_)


def test_the_optimum_matches_feature_counts(city_graph, planted):
    # Without a prior, maximum likelihood is feature matching: observed = expected feature counts, up to
    # the pull of the margin barrier (stationarity of likelihood + barrier).
    _, trips = planted
    subset = trips.subset(np.arange(400))
    model = MaxEntIRL(l2=0.0, tol=1e-8, max_iter=200).fit(city_graph, subset)
    _, gradient = mean_log_likelihood(city_graph, model.theta_, subset)
    barrier = margin_barrier(
        city_graph.ordering, city_graph.network, city_graph.features.values, city_graph.rewards(model.theta_)
    )
    assert barrier is not None
    used = np.abs(subset.feature_counts).sum(axis=0) > 0
    # (The barrier's gradient comes from power-iteration Perron vectors, so stationarity holds to ~1e-4.)
    assert np.max(np.abs(gradient[used] + barrier[1][used])) < 3e-4
    assert np.max(np.abs(barrier[1])) < 0.01  # far inside the margin the barrier hardly pulls


def test_cost_sign_constraint_and_l1(city_graph, planted):
    _, trips = planted
    subset = trips.subset(np.arange(300))
    constrained = MaxEntIRL(l2=5.0, prices=True).fit(city_graph, subset)
    assert np.all(constrained.theta_ <= 1e-12)
    free = MaxEntIRL(l2=5.0).fit(city_graph, subset)
    assert np.any(free.theta_ > 0.05)  # the planted motorway preference is a reward
    sparse = MaxEntIRL(l2=1.0, l1=200.0).fit(city_graph, subset)
    assert (np.abs(sparse.theta_) < 1e-3).sum() > (np.abs(free.theta_) < 1e-3).sum()


def test_fit_never_leaves_the_convergence_margin(city_graph, planted):
    _, trips = planted
    subset = trips.subset(np.arange(100))
    # A prior far outside the margin (θ = 0: ρ(A) is the branching factor of the network) and one whose
    # likelihood pulls toward divergence (cheap motorways): the fit starts inside and stays there.
    pull = city_graph.theta_from({"km_motorway": 3.0, "length_km": 0.5})
    for prior in (np.zeros(city_graph.n_features), pull):
        model = MaxEntIRL(l2=0.1, prior=prior, max_iter=30).fit(city_graph, subset)
        bound = spectral_radius_bound(city_graph.network, city_graph.rewards(model.theta_))
        assert bound <= MARGIN
        check_margin(city_graph, model.theta_)  # what the server checks before serving weights
        assert np.isfinite(model.log_likelihood_)
    with pytest.raises(DivergentRewardError, match="spectral radius"):
        check_margin(city_graph, pull)
    with pytest.raises(DivergentRewardError):
        city_graph.solver(np.full(city_graph.n_features, 5.0))


def test_warm_start_and_unfitted_errors(city_graph, planted):
    _, trips = planted
    subset = trips.subset(np.arange(200))
    with pytest.raises(NotFittedError):
        MaxEntIRL().score(city_graph, subset)
    model = MaxEntIRL(l2=5.0, warm_start=True).fit(city_graph, subset)
    first = model.n_iter_
    model.fit(city_graph, subset)
    assert model.n_iter_ < first
    with pytest.raises(ValueError, match="trip 0"):
        trip_data(city_graph, [np.array([0, city_graph.network.n_segments - 1])])


def test_hierarchical_shrinkage_beats_separate_fits(city_graph):
    rng = np.random.default_rng(40)
    _, _, drivers = planted_drivers(city_graph, 2, 3, rng, group_spread=0.5, user_spread=0.25)
    trips = simulate_trips(city_graph, drivers, 30, rng)
    data = trip_data(city_graph, [t.segments for t in trips])
    users = [t.user for t in trips]
    group_of = [t.group for t in trips]
    # Strengths up to 64 trips' worth: drivers planted this far apart are best shrunk moderately (the default
    # grid reaches 4096, where a driver's row is their parent's).
    strengths = (1.0, 4.0, 16.0, 64.0)
    weights = fit_hierarchical(city_graph, data, users, group_of, rng=np.random.default_rng(1), strengths=strengths)
    assert set(weights.users) == {d.user for d in drivers}
    assert weights.user_strength in strengths
    # Every level's weights are inside the convergence margin.
    for theta in [weights.population, *weights.groups.values(), *weights.users.values()]:
        assert spectral_radius_bound(city_graph.network, city_graph.rewards(theta)) <= MARGIN

    # Shrinkage toward the group is closer to each driver's truth than a fit on the driver's trips alone —
    # measured on the turn rewards θ·f, which is what the data identifies (``constant`` and ``log_choices``
    # nearly coincide on a grid city, so θ itself can trade one for the other).
    def reward_error(theta, truth):
        return float(np.sqrt(np.mean((city_graph.rewards(theta) - city_graph.rewards(truth)) ** 2)))

    errors_shrunk, errors_alone = [], []
    for driver in drivers:
        index = np.array([i for i, u in enumerate(users) if u == driver.user])
        alone = MaxEntIRL(l2=1.0).fit(city_graph, data.subset(index)).theta_
        errors_shrunk.append(reward_error(weights.users[driver.user], driver.theta))
        errors_alone.append(reward_error(alone, driver.theta))
    assert np.mean(errors_shrunk) < np.mean(errors_alone)
    # Held-out likelihood picked the strength: the weakest one was not best on these small samples.
    user_scores = weights.held_out["user"]
    assert user_scores[weights.user_strength] == max(user_scores.values())
    # Lookup falls back user -> group -> population.
    assert weights.theta_for("nobody", "g0") is weights.groups["g0"]
    assert weights.theta_for("nobody", "nowhere") is weights.population
    assert weights.scope_of(drivers[0].user) == "user" and weights.scope_of("x", "g1") == "group"


def test_one_newton_step_from_the_parent_lands_near_the_member_optimum(city_graph):
    # Drivers with a few trips each, shrunk toward their group's θ: with the group's pooled Fisher information
    # as the curvature, one Newton step from the prior gets most of the way to the converged fit, a few steps
    # nearly all of it; a driver's own few scores are no curvature at all (the step overshoots).
    rng = np.random.default_rng(41)
    _, _, drivers = planted_drivers(city_graph, 1, 4, rng, user_spread=0.35)
    pooled = trip_data(city_graph, [t.segments for t in simulate_trips(city_graph, drivers, 60, rng)])
    group_theta = MaxEntIRL(l2=1.0).fit(city_graph, pooled).theta_
    fisher = pooled_fisher(city_graph, pooled, group_theta)
    strength = 16.0
    shares: dict[int, list[float]] = {1: [], 3: []}
    for driver in drivers:
        data = trip_data(city_graph, [t.segments for t in simulate_trips(city_graph, [driver], 6, rng)])

        def objective(theta, data=data):
            value, _ = mean_log_likelihood(city_graph, theta, data)
            return value - 0.5 * strength / data.n_trips * float(np.sum((theta - group_theta) ** 2))

        full = MaxEntIRL(l2=strength, prior=group_theta).fit(city_graph, data).theta_
        at_prior, at_full = objective(group_theta), objective(full)
        assert at_full > at_prior
        for steps in shares:
            theta = newton_from_prior(city_graph, data, group_theta, strength, steps=steps, fisher=fisher)
            check_margin(city_graph, theta)  # inside the margin, exactly
            shares[steps].append((objective(theta) - at_prior) / (at_full - at_prior))
        # Without the pooled curvature the first step is a line-searched iteration: it never loses ground.
        assert objective(newton_from_prior(city_graph, data, group_theta, strength)) >= at_prior
    assert np.mean(shares[1]) >= 0.6 and np.mean(shares[3]) >= 0.9, shares


def test_trip_statistics_are_computed_once_per_origin_and_goal_pair(city_graph, planted):
    """Trips that share an origin, a goal or both (taxis entering and leaving a map at the same places) give the
    same log Z and expected counts as each trip computed alone, in the trips' own order."""
    from models.maxent.learning import TripData, TripPairs, trip_statistics
    from models.maxent.partition import PartitionSolver
    from models.maxent.residuals import entry_statistics

    population, data = planted
    rng = np.random.default_rng(7)
    index = np.concatenate([np.arange(40), rng.integers(0, 40, size=60)])  # 60 repeats of the first 40 trips
    trips = data.subset(rng.permutation(index))
    assert TripPairs.of(trips, city_graph.network.n_segments).n_pairs <= 40
    rewards = city_graph.rewards(population)
    solver = PartitionSolver(city_graph.ordering, rewards)
    log_z, expected = trip_statistics(city_graph, solver, rewards, trips)
    for i in range(0, trips.n_trips, 7):
        alone_z, alone_expected = trip_statistics(city_graph, solver, rewards, trips.subset(np.array([i])))
        np.testing.assert_allclose(log_z[i], alone_z[0], rtol=1e-12)
        np.testing.assert_allclose(expected[i], alone_expected[0], rtol=1e-9, atol=1e-12)
    # The residuals' entry counts: the repeated trips count as the distinct ones weighted by their repeats.
    entries_z, entries = entry_statistics(city_graph, solver, trips)
    np.testing.assert_allclose(entries_z, log_z, rtol=1e-12)
    first = data.subset(np.arange(40))
    repeats = np.bincount(index, minlength=40).astype(np.float64)
    weighted = TripData(first.origins, first.goals, first.feature_counts, repeats, first.entries)
    np.testing.assert_allclose(entries, entry_statistics(city_graph, solver, weighted)[1], rtol=1e-9, atol=1e-9)
    one_by_one = sum(entry_statistics(city_graph, solver, first.subset(np.array([i])))[1] for i in range(40))
    np.testing.assert_allclose(entry_statistics(city_graph, solver, first)[1], one_by_one, rtol=1e-9, atol=1e-9)
