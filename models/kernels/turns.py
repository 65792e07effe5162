"""Sums over turns: expected feature counts of a trip, turn rewards θ·f and reweighted costs, compiled."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from models.kernels.sparse import Sparse

# ---- sums over turns ----------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def trip_expected_features(
    sources: NDArray[np.int32],
    targets: NDArray[np.int32],
    forward: NDArray[np.float64],
    backward: NDArray[np.float64],
    scale: NDArray[np.float64],
    turn_weight: NDArray[np.float64],
    features: Sparse,
    n_features: int,
) -> NDArray[np.float64]:
    """(d, r) expected feature counts of r trips at once.

    Column c: Σ_turns forward[s, c] · turn_weight · backward[t, c] · scale[c] · f_turn — with Z(o_c→·),
    exp(r), Z(·→g_c) and 1/Z(o_c→g_c), the expected number of times each turn is taken times its features.
    ``features`` arrive by rows (CSR, k rows), since most turns have only a few non-zero features.
    """
    feature_indptr, feature_indices, feature_values = features
    k = sources.shape[0]
    r = forward.shape[1]
    out = np.zeros((n_features, r))
    coefficient = np.empty(r)
    for j in range(k):
        s = sources[j]
        t = targets[j]
        w = turn_weight[j]
        for c in range(r):
            coefficient[c] = forward[s, c] * backward[t, c] * scale[c] * w
        for p in range(feature_indptr[j], feature_indptr[j + 1]):
            column = feature_indices[p]
            value = feature_values[p]
            for c in range(r):
                out[column, c] += coefficient[c] * value
    return out


# ---- rewards -------------------------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def turn_rewards(
    features: Sparse,
    theta: NDArray[np.float64],
    turn_targets: NDArray[np.int32],
    segment_rewards: NDArray[np.float64],
    out: NDArray[np.float64],
) -> None:
    """In place: ``out[j]`` (k,) = θ·f_j over turn j's row of ``features`` (CSR), plus ``segment_rewards[t]``
    (m,) of the segment t it enters when that array is not empty (one pass, no (k, d) dense product)."""
    feature_indptr, feature_indices, feature_values = features
    with_segments = segment_rewards.shape[0] > 0
    for j in range(out.shape[0]):
        total = 0.0
        for p in range(feature_indptr[j], feature_indptr[j + 1]):
            total += feature_values[p] * theta[feature_indices[p]]
        if with_segments:
            total += segment_rewards[turn_targets[j]]
        out[j] = total


@njit(cache=True, nogil=True)
def reweighted_costs(graph: Sparse, potential: NDArray[np.float64], out: NDArray[np.float64]) -> None:
    """In place: ``out[j]`` (k,) = max(c_j + π_s − π_t, 0) for turn j from s to t of the turn graph (by rows,
    costs c) (Johnson's reweighting; the clip only absorbs rounding when π is a feasible potential)."""
    turn_offsets, turn_targets, turn_cost = graph
    for s in range(turn_offsets.shape[0] - 1):
        here = potential[s]
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            out[j] = max(turn_cost[j] + here - potential[turn_targets[j]], 0.0)
