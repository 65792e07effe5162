"""Maximum causal entropy IRL for stochastic dynamics P(s′ | s, a) (seed Eq. 9 and Appendix A).

When actions do not determine the next state (a pedestrian on a slippery slope, a driver at a congested
junction), path probabilities ∝ exp(θ·f) would let the model pick its luck. The causal version conditions
each action only on what is known when it is taken, which gives the soft Bellman recursion

    Q(s, a) = θ·f(s, a) + Σ_s′ P(s′ | s, a) V(s′),    V(s) = log Σ_a exp Q(s, a),    V(goal) = 0,

and the policy π(a | s) = exp(Q(s, a) − V(s)). The goal is absorbing: a trajectory ends when it arrives.
With deterministic dynamics this reduces to the path model with first-arrival semantics
(V(s) = log Z(s→g) − log Z(g→g) in ``models.maxent.partition``).

Actions are stored flat and grouped by state (CSR): ``action_offsets`` (S + 1,), ``action_state`` (A,),
``transitions`` a sparse row-stochastic (A, S) matrix and ``features`` (A, d).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from models.errors import DivergentRewardError
from models.maxent.optimize import minimize_lbfgs

_VALUE_LIMIT = 1e6  # soft values beyond this mean the recursion diverges


@dataclass(frozen=True, eq=False)
class StochasticMDP:
    """States, actions grouped by state, stochastic transitions and action features."""

    action_offsets: NDArray[np.int64]
    transitions: sp.csr_matrix
    features: NDArray[np.float64]

    def __post_init__(self) -> None:
        n_actions = int(self.action_offsets[-1])
        if self.transitions.shape != (n_actions, self.n_states):
            raise ValueError("transitions must have shape (n_actions, n_states)")
        if self.features.shape[0] != n_actions:
            raise ValueError("features must have one row per action")
        row_sums = np.asarray(self.transitions.sum(axis=1)).ravel()
        if not np.allclose(row_sums, 1.0):
            raise ValueError("every action's transition probabilities must sum to 1")

    @property
    def n_states(self) -> int:
        return int(self.action_offsets.shape[0] - 1)

    @property
    def n_actions(self) -> int:
        return int(self.action_offsets[-1])

    @property
    def action_state(self) -> NDArray[np.int64]:
        return np.repeat(np.arange(self.n_states), np.diff(self.action_offsets))


def _logsumexp_by_state(mdp: StochasticMDP, q: NDArray[np.float64]) -> NDArray[np.float64]:
    """(S,) log Σ_{a ∈ A(s)} exp q(a); −inf for a state without actions."""
    counts = np.diff(mdp.action_offsets)
    has = counts > 0
    starts = mdp.action_offsets[:-1][has]
    out = np.full(mdp.n_states, -np.inf)
    top = np.maximum.reduceat(q, starts)
    finite_top = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(invalid="ignore"):
        shifted = np.exp(q - np.repeat(finite_top, counts[has]))
    total = np.add.reduceat(shifted, starts)
    with np.errstate(divide="ignore"):
        out[has] = np.where(np.isfinite(top), finite_top + np.log(total), top)
    return out


def _proper_states(mdp: StochasticMDP, goal: int) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """States from which some policy reaches ``goal`` surely, and the actions that keep every successor
    among them ("safe" actions). Other states have V = −∞; unsafe actions have Q = −∞."""
    transitions = mdp.transitions
    state_of = mdp.action_state
    proper = np.ones(mdp.n_states, dtype=bool)
    while True:  # shrink to the largest set that the goal is surely reachable from
        leaves = transitions @ (~proper).astype(np.float64) > 0  # may slip out of the proper set
        safe = ~leaves & (state_of != goal)
        # Backward reachability of the goal through safe actions.
        reach = np.zeros(mdp.n_states, dtype=bool)
        reach[goal] = True
        safe_moves = sp.diags(safe.astype(np.float64)) @ transitions  # (A, S)
        frontier = reach.copy()
        while frontier.any():
            into = np.asarray(safe_moves @ frontier.astype(np.float64)).ravel() > 0  # actions reaching the frontier
            newly = np.zeros(mdp.n_states, dtype=bool)
            newly[state_of[into]] = True
            newly &= ~reach
            reach |= newly
            frontier = newly
        if np.array_equal(reach, proper):
            return proper, safe
        proper = reach


def soft_value_iteration(
    mdp: StochasticMDP, rewards: NDArray[np.float64], goal: int, *, tol: float = 1e-12, max_iter: int = 200
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(S,) soft values V and (A,) soft Q-values for reaching ``goal``: the fixed point of the soft Bellman
    operator, found by soft policy iteration (evaluate the current stochastic policy exactly by a sparse
    linear solve, then improve it to softmax(Q)) — the Newton method for this fixed point, converging in a
    handful of sweeps where plain value iteration needs thousands. States that cannot surely reach the goal
    get −∞. Values beyond ``_VALUE_LIMIT``, a singular evaluation or no convergence mean the rewards admit
    no finite solution: ``DivergentRewardError``."""
    proper, safe = _proper_states(mdp, goal)
    if not proper[goal]:
        raise ValueError(f"goal {goal} is not a state")
    state_of = mdp.action_state
    counts = np.bincount(state_of[safe], minlength=mdp.n_states).astype(np.float64)
    policy = np.where(safe, 1.0 / np.maximum(counts[state_of], 1.0), 0.0)  # uniform over safe actions
    values = np.full(mdp.n_states, -np.inf)
    inside = np.nonzero(proper)[0]
    position = np.full(mdp.n_states, -1)
    position[inside] = np.arange(inside.shape[0])
    by_state = sp.csr_matrix(
        (np.ones(mdp.n_actions), (state_of, np.arange(mdp.n_actions))), shape=(mdp.n_states, mdp.n_actions)
    )
    for _ in range(max_iter):
        with np.errstate(divide="ignore", invalid="ignore"):
            entropy_reward = np.where(policy > 0, policy * (rewards - np.log(policy)), 0.0)
        gain = np.asarray(by_state @ entropy_reward).ravel()
        step = (by_state @ sp.diags(policy) @ mdp.transitions).tocsr()[inside][:, inside]
        system = (sp.identity(inside.shape[0], format="csr") - step).tolil()
        goal_row = position[goal]
        system[goal_row, :] = 0.0
        system[goal_row, goal_row] = 1.0
        rhs = gain[inside]
        rhs[goal_row] = 0.0
        try:
            evaluated = spla.spsolve(system.tocsc(), rhs)
        except RuntimeError:
            raise DivergentRewardError("the soft policy never reaches the goal: the rewards diverge") from None
        if not np.all(np.isfinite(evaluated)) or np.max(evaluated) > _VALUE_LIMIT:
            raise DivergentRewardError("soft values grow without bound: the rewards are not costly enough")
        values = np.full(mdp.n_states, -np.inf)
        values[inside] = evaluated
        with np.errstate(invalid="ignore"):
            q = np.where(safe, rewards + _expected_next(mdp.transitions, values), -np.inf)
        improved = _logsumexp_by_state(mdp, q)
        improved[goal] = 0.0
        gap = np.max(np.abs(improved[inside] - values[inside]))
        values = improved
        with np.errstate(invalid="ignore"):
            policy = np.where(safe, np.exp(q - values[state_of]), 0.0)
        if gap <= tol * (1.0 + np.max(np.abs(values[inside]))):
            return values, q
    raise DivergentRewardError(f"soft policy iteration did not settle in {max_iter} sweeps")


def _expected_next(transitions: sp.csr_matrix, values: NDArray[np.float64]) -> NDArray[np.float64]:
    """(A,) Σ_s′ P(s′|s,a) V(s′), exactly −∞ when any reachable s′ has V = −∞ (a sparse product would
    multiply −∞ by 0 for absent entries, so −∞ successors are handled apart)."""
    dead = ~np.isfinite(values)
    finite_values = np.where(dead, 0.0, values)
    out = transitions @ finite_values
    if dead.any():
        reaches_dead = (transitions @ dead.astype(np.float64)) > 0
        out = np.where(reaches_dead, -np.inf, out)
    return np.asarray(out)


def causal_policy(mdp: StochasticMDP, values: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
    """(A,) π(a | s) = exp(Q(s, a) − V(s)); 0 in states whose value is −∞."""
    state_value = values[mdp.action_state]
    with np.errstate(invalid="ignore"):
        policy = np.exp(q - state_value)
    return np.where(np.isfinite(state_value), policy, 0.0)


def state_visitation(mdp: StochasticMDP, policy: NDArray[np.float64], start: int, goal: int) -> NDArray[np.float64]:
    """(S,) expected visits of each state on a trajectory from ``start`` until it reaches ``goal``
    (absorbing; its arrival counts once): D solves (I − Pπᵀ) D = e_start with the goal's row of Pπ zeroed."""
    weights = policy.copy()
    weights[mdp.action_state == goal] = 0.0
    moves = sp.diags(weights) @ mdp.transitions  # (A, S)
    by_state = sp.csr_matrix(
        (np.ones(mdp.n_actions), (mdp.action_state, np.arange(mdp.n_actions))), shape=(mdp.n_states, mdp.n_actions)
    )
    step = (by_state @ moves).tocsc()  # (S, S): P(s → s′) under π
    system = (sp.identity(mdp.n_states, format="csc") - step.T).tocsc()
    unit = np.zeros(mdp.n_states)
    unit[start] = 1.0
    return np.asarray(spla.spsolve(system, unit))


def expected_action_counts(
    mdp: StochasticMDP, policy: NDArray[np.float64], visits: NDArray[np.float64], goal: int
) -> NDArray[np.float64]:
    """(A,) expected number of times each action is taken: D(s) π(a | s), none at the goal."""
    counts = visits[mdp.action_state] * policy
    counts[mdp.action_state == goal] = 0.0
    return counts


@dataclass(frozen=True)
class Demonstration:
    """A trajectory: ``states`` (n + 1,) visited, ``actions`` (n,) taken (flat action ids); it ends at its
    goal, ``states[-1]``."""

    states: NDArray[np.int64]
    actions: NDArray[np.int64]


def causal_log_likelihood(
    mdp: StochasticMDP, theta: NDArray[np.float64], demonstrations: Sequence[Demonstration]
) -> tuple[float, NDArray[np.float64]]:
    """Mean causal log-likelihood Σ_t log π(a_t | s_t) of the demonstrations and its gradient
    mean(f̃ − E[f]); −∞ when θ diverges."""
    if not demonstrations:
        raise ValueError("no demonstrations")
    rewards = mdp.features @ theta
    total = 0.0
    gradient = np.zeros(mdp.features.shape[1])
    by_goal: dict[int, list[Demonstration]] = {}
    for demo in demonstrations:
        by_goal.setdefault(int(demo.states[-1]), []).append(demo)
    try:
        for goal, demos in by_goal.items():
            values, q = soft_value_iteration(mdp, rewards, goal)
            policy = causal_policy(mdp, values, q)
            with np.errstate(divide="ignore"):
                log_policy = np.log(policy)
            for demo in demos:
                total += float(log_policy[demo.actions].sum())
                visits = state_visitation(mdp, policy, int(demo.states[0]), goal)
                expected = expected_action_counts(mdp, policy, visits, goal) @ mdp.features
                gradient += mdp.features[demo.actions].sum(axis=0) - expected
    except DivergentRewardError:
        return -math.inf, np.zeros_like(gradient)
    n = len(demonstrations)
    return total / n, gradient / n


class MaxCausalEntIRL:
    """Maximum causal entropy IRL for a ``StochasticMDP`` (scikit-learn style; ``l2`` in demonstrations).
    Learned: ``theta_``, ``n_iter_``, ``converged_``, ``log_likelihood_``."""

    def __init__(self, *, l2: float = 1.0, max_iter: int = 200, tol: float = 1e-7) -> None:
        self.l2 = l2
        self.max_iter = max_iter
        self.tol = tol

    def fit(
        self, mdp: StochasticMDP, demonstrations: Sequence[Demonstration], theta0: NDArray[np.float64] | None = None
    ) -> MaxCausalEntIRL:
        if not demonstrations:
            raise ValueError("no demonstrations to learn from")
        d = mdp.features.shape[1]
        n = len(demonstrations)
        start = np.full(d, -1.0) if theta0 is None else np.asarray(theta0, dtype=np.float64)

        def loss(theta: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
            value, gradient = causal_log_likelihood(mdp, theta, demonstrations)
            if not math.isfinite(value):
                return math.inf, np.zeros(d)
            return (-value + 0.5 * self.l2 / n * float(theta @ theta), -gradient + self.l2 / n * theta)

        result = minimize_lbfgs(loss, start, max_iter=self.max_iter, gtol=self.tol)
        self.theta_ = result.x
        self.n_iter_ = result.n_iter
        self.converged_ = result.converged
        self.log_likelihood_ = causal_log_likelihood(mdp, self.theta_, demonstrations)[0]
        return self


GRID_MOVES = ((0, 1), (1, 0), (0, -1), (-1, 0))  # north, east, south, west as (dx, dy)


def slippery_grid(terrain: NDArray[np.int64], n_terrains: int, slip: float = 0.1) -> StochasticMDP:
    """A pedestrian grid: cells of ``terrain`` (height, width) types, four moves per cell; a move goes where
    intended with probability 1 − 2·slip and slips to either side with ``slip`` each (a wall means staying).
    Features of an action: one-hot terrain of the cell being left, and a constant (per step)."""
    if not 0.0 <= slip < 0.5:
        raise ValueError("slip must lie in [0, 0.5)")
    height, width = terrain.shape
    n_states = height * width
    rows, cols, probs = [], [], []
    features = np.zeros((4 * n_states, n_terrains + 1))
    for y in range(height):
        for x in range(width):
            s = y * width + x
            for a, (dx, dy) in enumerate(GRID_MOVES):
                action = 4 * s + a
                features[action, terrain[y, x]] = 1.0
                features[action, n_terrains] = 1.0
                left = GRID_MOVES[(a - 1) % 4]
                right = GRID_MOVES[(a + 1) % 4]
                for (mx, my), p in (((dx, dy), 1.0 - 2.0 * slip), (left, slip), (right, slip)):
                    if p == 0.0:
                        continue
                    nx, ny = x + mx, y + my
                    target = ny * width + nx if 0 <= nx < width and 0 <= ny < height else s
                    rows.append(action)
                    cols.append(target)
                    probs.append(p)
    transitions = sp.csr_matrix((probs, (rows, cols)), shape=(4 * n_states, n_states))
    transitions.sum_duplicates()
    return StochasticMDP(
        action_offsets=np.arange(0, 4 * n_states + 1, 4, dtype=np.int64),
        transitions=transitions,
        features=features,
    )


def sample_demonstration(
    mdp: StochasticMDP,
    policy: NDArray[np.float64],
    start: int,
    goal: int,
    rng: np.random.Generator,
    *,
    max_steps: int = 10_000,
) -> Demonstration:
    """A trajectory from ``start`` to ``goal`` following ``policy`` under the stochastic transitions."""
    states: list[int] = [start]
    actions: list[int] = []
    at = start
    transitions = mdp.transitions
    for _ in range(max_steps):
        if at == goal:
            return Demonstration(np.array(states), np.array(actions, dtype=np.int64))
        span = slice(mdp.action_offsets[at], mdp.action_offsets[at + 1])
        p = policy[span]
        action = int(span.start + rng.choice(p.shape[0], p=p / p.sum()))
        row = slice(transitions.indptr[action], transitions.indptr[action + 1])
        nxt = transitions.indices[row]
        at = int(nxt[rng.choice(nxt.shape[0], p=transitions.data[row])])
        actions.append(action)
        states.append(at)
    raise RuntimeError("the demonstration did not reach its goal")
