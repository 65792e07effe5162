import numpy as np
import pytest

from models.errors import DivergentRewardError
from models.maxent.partition import PartitionSolver, TurnGraphOrdering
from models.maxent.stochastic import (
    MaxCausalEntIRL,
    causal_log_likelihood,
    causal_policy,
    expected_action_counts,
    sample_demonstration,
    slippery_grid,
    soft_value_iteration,
    state_visitation,
)


def dense_soft_value_iteration(mdp, rewards, goal, sweeps=100_000):
    """Reference: the soft Bellman recursion written out with dense arrays and explicit loops."""
    transitions = mdp.transitions.toarray()
    values = np.full(mdp.n_states, -50.0)  # a finite start: slips make −∞ states poison every neighbour
    values[goal] = 0.0
    for _ in range(sweeps):
        new = np.empty(mdp.n_states)
        q = np.empty(mdp.n_actions)
        for s in range(mdp.n_states):
            qs = []
            for a in range(mdp.action_offsets[s], mdp.action_offsets[s + 1]):
                successors = transitions[a] > 0
                if np.any(~np.isfinite(values[successors])):
                    q[a] = -np.inf
                else:
                    q[a] = rewards[a] + transitions[a, successors] @ values[successors]
                qs.append(q[a])
            qs = np.array(qs)
            top = qs.max()
            new[s] = top + np.log(np.exp(qs - top).sum()) if np.isfinite(top) else -np.inf
        new[goal] = 0.0
        if np.max(np.abs(new - values)) < 1e-12:
            return new, q
        values = new
    raise AssertionError("reference did not converge")


@pytest.fixture(scope="module")
def grid():
    rng = np.random.default_rng(60)
    terrain = rng.integers(0, 3, size=(4, 5))
    mdp = slippery_grid(terrain, 3, slip=0.15)
    theta = np.array([-0.3, -1.0, -2.0, -1.6])  # 4 moves: a step must cost more than log 4
    return mdp, theta


def test_soft_values_match_a_dense_reference(grid):
    mdp, theta = grid
    rewards = mdp.features @ theta
    goal = 13
    values, q = soft_value_iteration(mdp, rewards, goal)
    expected_values, expected_q = dense_soft_value_iteration(mdp, rewards, goal)
    np.testing.assert_allclose(values, expected_values, atol=1e-9)
    policy = causal_policy(mdp, values, q)
    expected_policy = np.exp(expected_q - expected_values[mdp.action_state])
    keep = mdp.action_state != goal
    np.testing.assert_allclose(policy[keep], expected_policy[keep], atol=1e-9)
    sums = np.add.reduceat(policy, mdp.action_offsets[:-1])
    np.testing.assert_allclose(sums[np.arange(mdp.n_states) != goal], 1.0, atol=1e-12)


def test_deterministic_dynamics_reduce_to_the_path_model(grid):
    mdp0, theta = grid
    terrain = np.argmax(mdp0.features[::4, :3], axis=1).reshape(4, 5)
    mdp = slippery_grid(terrain, 3, slip=0.0)
    rewards = mdp.features @ theta
    goal = 7
    values, _ = soft_value_iteration(mdp, rewards, goal)
    # The same moves as a turn graph: each action is a "turn" into the cell it reaches.
    targets = mdp.transitions.indices.astype(np.int32)
    solver = PartitionSolver(TurnGraphOrdering.for_turns(mdp.action_offsets, targets), rewards)
    log_z = solver.log_z_to(goal)
    np.testing.assert_allclose(values, log_z - log_z[goal], atol=1e-9)  # first arrival ends the trip


def test_visitation_matches_a_dense_solve(grid):
    mdp, theta = grid
    rewards = mdp.features @ theta
    start, goal = 0, 19
    values, q = soft_value_iteration(mdp, rewards, goal)
    policy = causal_policy(mdp, values, q)
    visits = state_visitation(mdp, policy, start, goal)
    step = np.zeros((mdp.n_states, mdp.n_states))
    transitions = mdp.transitions.toarray()
    for a, s in enumerate(mdp.action_state):
        if s != goal:
            step[s] += policy[a] * transitions[a]
    expected = np.linalg.solve(np.eye(mdp.n_states) - step.T, np.eye(mdp.n_states)[start])
    np.testing.assert_allclose(visits, expected, rtol=1e-10)
    assert visits[goal] == pytest.approx(1.0)  # every trajectory arrives once
    counts = expected_action_counts(mdp, policy, visits, goal)
    assert counts.sum() == pytest.approx(visits.sum() - 1.0)  # one action per visit before arriving


def test_planted_weights_are_recovered_under_slippery_dynamics():
    rng = np.random.default_rng(61)
    terrain = rng.integers(0, 3, size=(7, 7))
    mdp = slippery_grid(terrain, 3, slip=0.1)
    theta = np.array([-0.2, -1.2, -2.5, -1.5])
    rewards = mdp.features @ theta
    demonstrations = []
    goals = rng.integers(0, mdp.n_states, 12)
    for goal in goals:
        values, q = soft_value_iteration(mdp, rewards, int(goal))
        policy = causal_policy(mdp, values, q)
        for start in rng.integers(0, mdp.n_states, 25):
            if start != goal:
                demonstrations.append(sample_demonstration(mdp, policy, int(start), int(goal), rng))
    model = MaxCausalEntIRL(l2=1.0).fit(mdp, demonstrations)
    cosine = model.theta_ @ theta / np.linalg.norm(model.theta_) / np.linalg.norm(theta)
    assert cosine >= 0.98
    assert model.log_likelihood_ >= causal_log_likelihood(mdp, theta, demonstrations)[0] - 1e-3  # L2 costs a little


def test_rewards_that_never_cost_diverge(grid):
    mdp, _ = grid
    with pytest.raises(DivergentRewardError):
        soft_value_iteration(mdp, np.full(mdp.n_actions, 0.5), 3)
    # Just under the entropy of four moves per step, the soft values still diverge.
    with pytest.raises(DivergentRewardError):
        soft_value_iteration(mdp, np.full(mdp.n_actions, -0.9 * np.log(4.0)), 3)
    soft_value_iteration(mdp, np.full(mdp.n_actions, -1.2 * np.log(4.0)), 3)
    value, gradient = causal_log_likelihood(mdp, np.full(4, 0.5), [_demo()])
    assert value == -np.inf and np.all(gradient == 0)


def _demo():
    from models.maxent.stochastic import Demonstration

    return Demonstration(np.array([0, 3]), np.array([0]))
