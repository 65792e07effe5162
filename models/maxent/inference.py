"""Inference in the MaxEnt path model from partition functions: turn probabilities, path probabilities,
path densities and expected feature counts.

All inputs are arrays: ``rewards`` (k,) = θ·f per turn, turn ``sources``/``targets`` (k,), and log partition
vectors from ``models.maxent.partition`` — ``log_z_to`` (m,) = log Z(s→g) for one goal g, ``log_z_from`` (m,) =
log Z(o→s) for one origin o. Path semantics are those of ``models.maxent.partition`` (a path may pass its goal
before it ends there; at the goal a driver stops with probability 1 / Z(g→g)).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def turn_log_probabilities(
    rewards: NDArray[np.float64],
    sources: NDArray[np.int32],
    targets: NDArray[np.int32],
    log_z_to: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(k,) log P(turn | at its source segment, heading to g)  (seed Eq. 8):

        P(s→t | s, g) = exp(r_{s→t}) Z(t→g) / Z(s→g).

    For every s ≠ g these sum to 1 over the turns out of s; at s = g they sum to 1 − P(stop at g)
    (see ``stop_log_probability``).
    """
    return rewards + log_z_to[targets] - log_z_to[sources]


def stop_log_probability(log_z_to: NDArray[np.float64], goal: int) -> float:
    """log P(the trip ends | it is at its goal g) = −log Z(g→g)."""
    return float(-log_z_to[goal])


def path_log_probability(
    rewards: NDArray[np.float64], path_turns: NDArray[np.int64], log_z_origin_goal: float
) -> float:
    """log P(ζ | o, g) = Σ_{turns of ζ} r − log Z(o→g)  (seed Eq. 6) for a path from o to g."""
    return float(rewards[path_turns].sum() - log_z_origin_goal)


def segment_visits(log_z_from: NDArray[np.float64], log_z_to: NDArray[np.float64], origin: int) -> NDArray:
    """(m,) path density: expected visits of every segment on a trip o→g  (seed Eq. 13, forward–backward):

        D_s = Z(o→s) Z(s→g) / Z(o→g).

    A visit is an arrival (the origin's initial presence counts once, the final arrival at g counts).
    ``log_z_to[origin]`` is log Z(o→g).
    """
    return np.exp(log_z_from + log_z_to - log_z_to[origin])


def turn_visits(
    rewards: NDArray[np.float64],
    sources: NDArray[np.int32],
    targets: NDArray[np.int32],
    log_z_from: NDArray[np.float64],
    log_z_to: NDArray[np.float64],
    origin: int,
) -> NDArray[np.float64]:
    """(k,) expected number of times each turn is taken on a trip o→g:
    Z(o→s) exp(r_{s→t}) Z(t→g) / Z(o→g)."""
    return np.exp(log_z_from[sources] + rewards + log_z_to[targets] - log_z_to[origin])


def expected_features(turn_counts: NDArray[np.float64], features: NDArray[np.float64]) -> NDArray[np.float64]:
    """(d,) expected feature counts E[f_ζ] = Σ_turns E[count] f_turn, from (k,) counts and (k, d) features."""
    return turn_counts @ features


def destination_log_posterior(
    log_prior: NDArray[np.float64],
    log_z_from_origin: NDArray[np.float64],
    log_z_from_current: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(m,) log P(g | trip so far o→…→x) for every goal g  (seed Eq. 15):

        P(g | o→x) ∝ P(g) Z(x→g) / Z(o→g),

    normalised over g. ``log_z_from_origin`` is log Z(o→·) (computed once per trip), ``log_z_from_current``
    is log Z(x→·). The reward of the trip so far is common to every g and cancels. A goal out of reach from
    x (Z(x→g) = 0, possible on a network that is not strongly connected) has probability 0.
    """
    with np.errstate(invalid="ignore"):
        score = np.where(np.isfinite(log_z_from_current), log_prior + log_z_from_current - log_z_from_origin, -np.inf)
    top = np.max(score)
    return score - (top + np.log(np.sum(np.exp(score - top))))
