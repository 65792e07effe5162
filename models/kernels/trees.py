"""Best-path trees, compiled: feature sums along the cheapest routes from an origin (the margin's and
the learner's loss-augmented searches) and the spectral bound that certifies a weights row."""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

from models.kernels.heap import heap_pop, heap_push
from models.kernels.paths import Landmarks, bound_to_set, relax, search_arrays, set_bounds
from models.kernels.sparse import Sparse


@njit(cache=True, nogil=True)
def tree_feature_sums(
    order: NDArray[np.int64],
    next_turn: NDArray[np.int64],
    turn_targets: NDArray[np.int32],
    features: Sparse,
    out: NDArray[np.float64],
) -> None:
    """In place: ``out[s]`` (m, d) = the summed ``features`` (k, d by rows) of the best path from s to the goal of a
    shortest-path tree, where ``next_turn[s]`` is s's turn on that path (−1 at the goal and where the goal
    is out of reach: those rows stay as given, normally 0). ``order`` lists segments by increasing distance
    to the goal, so every turn's target is finished before its source."""
    feature_indptr, feature_indices, feature_values = features
    for i in range(order.shape[0]):
        s = order[i]
        j = next_turn[s]
        if j < 0:
            continue
        t = turn_targets[j]
        for c in range(out.shape[1]):
            out[s, c] = out[t, c]
        for p in range(feature_indptr[j], feature_indptr[j + 1]):
            out[s, feature_indices[p]] += feature_values[p]


@njit(cache=True, nogil=True)
def power_bound(
    a: Sparse,
    v: NDArray[np.float64],
    iterations: int,
    tol: float,
    patience: int,
    floor: float,
) -> tuple[float, float]:
    """Power iterations on (A + I) / 2 for a non-negative CSR matrix A, updating the positive start vector
    ``v`` in place; returns (the least Collatz–Wielandt bound max_s (A v)_s / v_s seen — an upper bound on
    ρ(A) for every v > 0 — and the Rayleigh estimate vᵀAv / vᵀv at the last v). Stops once the bound has not
    fallen by a relative ``tol`` for ``patience`` iterations."""
    indptr, indices, data = a
    n = v.shape[0]
    product = np.empty(n)
    best = np.inf
    estimate = np.nan
    since = 0
    for _ in range(iterations):
        bound = 0.0
        top = 0.0
        numerator = 0.0
        denominator = 0.0
        for s in range(n):
            total = 0.0
            for j in range(indptr[s], indptr[s + 1]):
                total += data[j] * v[indices[j]]
            product[s] = total
            ratio = total / v[s]
            if ratio > bound:
                bound = ratio
            numerator += total * v[s]
            denominator += v[s] * v[s]
        estimate = numerator / denominator
        if bound < best * (1.0 - tol):
            best = bound
            since = 0
        else:
            if bound < best:
                best = bound
            since += 1
            if since >= patience:
                break
        for s in range(n):
            value = 0.5 * (product[s] + v[s])
            product[s] = value
            if value > top:
                top = value
        for s in range(n):
            value = product[s] / top
            v[s] = value if value > floor else floor
    return best, min(estimate, best)


@njit(cache=True, nogil=True)
def tree_path_sums(
    order: NDArray[np.int64], predecessor: NDArray[np.int64], values: NDArray[np.float64], out: NDArray[np.float64]
) -> None:
    """In place: ``out[s]`` (m, c) = ``out[p]`` + ``values[s]`` where p = ``predecessor[s]`` is s's parent in a
    shortest-path tree from a root (−1 at the root and where out of reach: those rows stay as given).
    ``order`` lists the reached segments by increasing distance from the root, parents before children."""
    for i in range(order.shape[0]):
        s = order[i]
        p = predecessor[s]
        if p < 0:
            continue
        for c in range(out.shape[1]):
            out[s, c] = out[p, c] + values[s, c]


@njit(cache=True, nogil=True)
def sums_to_targets(
    graph: Sparse,
    turn_sources: NDArray[np.int32],
    origin: int,
    targets: NDArray[np.int64],
    values: NDArray[np.float64],
    out: NDArray[np.float64],
    back: NDArray[np.int64],
    landmarks: Landmarks,
) -> int:
    """In place: ``out[i]`` (q, c) = the sum of ``values`` (m, c) over the segments after ``origin`` on the
    cheapest route (over ``graph``, the turn graph by rows with non-negative costs, whose turn j leaves
    ``turn_sources[j]``) to ``targets[i]``, from one search that stops once every target is settled. Rows of
    targets out of reach stay as given (NaN, normally). ``back`` (m,), filled with −1 by the caller: the turn
    into each settled segment on its cheapest route (the routes themselves).

    The search is an A* towards the targets not yet settled (``bound_to_set`` on the ``landmarks``; L = 0
    makes it Dijkstra's): each time a target is settled, the bound is remade for those left and the
    heap re-keyed. A minimum of consistent bounds is consistent, and under a consistent bound a settled
    segment's distance is final whichever bound settled it, so every route is a cheapest one; the search
    heads for the nearest targets and settles far fewer segments than a Dijkstra out to the farthest.
    Returns the number of segments settled."""
    m = values.shape[0]
    c = values.shape[1]
    n_landmarks = landmarks.from_landmark.shape[1]
    keys, items, settled_flag, improved = search_arrays(m, graph.indices.shape[0], 0)
    distance = np.full(m, np.inf)
    sums = np.empty((m, c))
    open_target = np.zeros(m, dtype=np.bool_)
    remaining = 0
    for i in range(targets.shape[0]):
        if not open_target[targets[i]]:
            open_target[targets[i]] = True
            remaining += 1
    no_end_cost = np.zeros(targets.shape[0])
    to_set_from = np.empty(n_landmarks)
    from_set_to = np.empty(n_landmarks)
    set_bounds(targets, no_end_cost, open_target, landmarks, to_set_from, from_set_to)
    distance[origin] = 0.0
    sums[origin, :] = 0.0
    size = heap_push(keys, items, 0, 0.0, origin)
    settled = 0
    while size > 0 and remaining > 0:
        s = items[0]
        size = heap_pop(keys, items, size)
        if settled_flag[s]:
            continue  # a stale heap entry
        settled_flag[s] = True
        settled += 1
        if back[s] >= 0:
            p = turn_sources[back[s]]
            for j in range(c):
                sums[s, j] = sums[p, j] + values[s, j]
        if open_target[s]:
            open_target[s] = False
            remaining -= 1
            if remaining > 0 and n_landmarks > 0:  # aim at the targets left: re-key what is open
                set_bounds(targets, no_end_cost, open_target, landmarks, to_set_from, from_set_to)
                kept = 0
                for e in range(size):
                    t = items[e]
                    if not settled_flag[t]:  # open (a segment's stale duplicates are dropped: flagged for now)
                        items[kept] = t
                        kept += 1
                        settled_flag[t] = True
                for e in range(kept):
                    settled_flag[items[e]] = False
                size = 0
                for e in range(kept):
                    t = items[e]
                    h = bound_to_set(t, 0.0, to_set_from, from_set_to, landmarks)
                    size = heap_push(keys, items, size, distance[t] + h, t)
        for e in range(relax(s, graph, distance, settled_flag, back, improved)):
            t = improved[e]
            h = bound_to_set(t, 0.0, to_set_from, from_set_to, landmarks)
            size = heap_push(keys, items, size, distance[t] + h, t)
    for i in range(targets.shape[0]):
        t = targets[i]
        if settled_flag[t]:
            for j in range(c):
                out[i, j] = sums[t, j]
    return settled
