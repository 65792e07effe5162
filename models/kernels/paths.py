"""Shortest paths over the turn graph, compiled: Dijkstra from one segment, A* to one goal and to the
cheapest of many targets (great-circle and ALT landmark bounds), and a feasible potential for negative costs.
Every search shares ``heap``'s binary heap and ``relax``; the matcher's searches share the heap.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from models.kernels.heap import heap_pop, heap_push
from models.kernels.sparse import Sparse


class Landmarks(NamedTuple):
    """The ALT landmark distances a search is bounded by: ``from_landmark`` (m, L) d(L, s) from each landmark to
    every segment, ``to_landmark`` (m, L) d(s, L) from every segment to it (L may be 0: no landmark bound), taken
    under other costs when borrowed (``RoutePlanner.borrow_landmarks``): then α = ``scale`` and φ = ``shift``
    (m,) make α·d + φ(s) − φ(g) a bound on the searched costs (their own: α = 1, φ = 0)."""

    from_landmark: NDArray[np.float64]
    to_landmark: NDArray[np.float64]
    scale: float
    shift: NDArray[np.float64]


class GreatCircle(NamedTuple):
    """The great-circle bound of a search: each segment's end (m,) in radians, and the least cost per metre of
    any turn over the segment it enters (0 disables the bound)."""

    lon_rad: NDArray[np.float64]
    lat_rad: NDArray[np.float64]
    cost_per_metre: float


@njit(cache=True, nogil=True)
def search_arrays(
    m: int, k: int, extra: int
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_], NDArray[np.int64]]:
    """A search's own arrays on a graph of m segments and k turns: the heap's keys and items (room for every
    turn and ``extra`` starts), the settled flags (m,), and ``relax``'s list of improved segments (k + 1,)."""
    heap = k + extra + 1
    keys = np.empty(heap)
    items = np.empty(heap, dtype=np.int64)
    return keys, items, np.zeros(m, dtype=np.bool_), np.empty(k + 1, dtype=np.int64)


@njit(cache=True, nogil=True)
def relax(
    s: int,
    graph: Sparse,
    distance: NDArray[np.float64],
    settled_flag: NDArray[np.bool_],
    predecessor_turn: NDArray[np.int64],
    improved: NDArray[np.int64],
) -> int:
    """Dijkstra's relaxation of the turns out of settled segment ``s`` (``graph``: the turn graph by rows with
    non-negative costs): a cheaper way into an unsettled segment updates its ``distance`` and
    ``predecessor_turn`` (the turn into it) and lists it in ``improved`` (room for the out-degree); returns how
    many were listed, for the caller to push under its own bound."""
    turn_offsets, turn_targets, turn_cost = graph
    d = distance[s]
    n = 0
    for j in range(turn_offsets[s], turn_offsets[s + 1]):
        t = turn_targets[j]
        candidate = d + turn_cost[j]
        if candidate < distance[t] and not settled_flag[t]:
            distance[t] = candidate
            predecessor_turn[t] = j
            improved[n] = t
            n += 1
    return n


@njit(cache=True, nogil=True)
def one_to_all(graph: Sparse, source: int, distance: NDArray[np.float64]) -> None:
    """Dijkstra from ``source`` over a graph by rows (``indptr`` (m + 1,), ``indices`` (k,), non-negative costs
    ``data`` (k,)): ``distance`` (m,) ← the cheapest cost to every vertex (+inf out of reach). Binary heap with lazy
    deletion, without the interpreter lock (scipy's ``dijkstra`` holds it: a landmark build stalled requests)."""
    distance[:] = np.inf
    keys, items, settled_flag, improved = search_arrays(distance.shape[0], graph.indices.shape[0], 0)
    predecessor_turn = np.empty(distance.shape[0], dtype=np.int64)
    distance[source] = 0.0
    size = heap_push(keys, items, 0, 0.0, source)
    while size > 0:
        s = items[0]
        size = heap_pop(keys, items, size)
        if settled_flag[s]:
            continue  # a stale heap entry
        settled_flag[s] = True
        for e in range(relax(s, graph, distance, settled_flag, predecessor_turn, improved)):
            t = improved[e]
            size = heap_push(keys, items, size, distance[t], t)


@njit(cache=True, nogil=True)
def _haversine_rad(lon1: float, lat1: float, lon2: float, lat2: float) -> float:
    h = np.sin((lat2 - lat1) / 2.0) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin((lon2 - lon1) / 2.0) ** 2
    return 2.0 * 6_371_008.8 * np.arcsin(np.sqrt(min(h, 1.0)))


@njit(cache=True, nogil=True)
def _lower_bound(s: int, goal: int, circle: GreatCircle, landmarks: Landmarks) -> float:
    """An admissible, consistent bound on the cost s→goal: the larger of the great-circle bound and the ALT
    landmark bound α·max_L max(d(L, g) − d(L, s), d(s, L) − d(g, L)) + φ(s) − φ(g) (triangle inequality), the
    ``landmarks``' distances d, their scale α and shift φ (``Landmarks``)."""
    from_landmark, to_landmark, landmark_scale, landmark_shift = landmarks
    end_lon_rad, end_lat_rad, cost_per_metre = circle
    bound = 0.0
    if cost_per_metre > 0.0:
        bound = cost_per_metre * _haversine_rad(end_lon_rad[s], end_lat_rad[s], end_lon_rad[goal], end_lat_rad[goal])
    n_landmarks = from_landmark.shape[1]
    if n_landmarks == 0:
        return bound
    alt = -np.inf
    for landmark in range(n_landmarks):
        ahead = from_landmark[goal, landmark] - from_landmark[s, landmark]
        if ahead > alt:
            alt = ahead
        behind = to_landmark[s, landmark] - to_landmark[goal, landmark]
        if behind > alt:
            alt = behind
    return max(bound, landmark_scale * alt + landmark_shift[s] - landmark_shift[goal])


@njit(cache=True, nogil=True)
def astar(
    graph: Sparse,
    circle: GreatCircle,
    landmarks: Landmarks,
    origin: int,
    goal: int,
    distance: NDArray[np.float64],
    predecessor_turn: NDArray[np.int64],
) -> int:
    """A* over the turn graph (by rows, non-negative turn costs) from ``origin`` to ``goal``.

    Bounds (see ``_lower_bound``): the ``circle``'s cost per metre × great-circle distance between segment
    ends, admissible when no turn costs less per metre of the segment it enters, and the ``landmarks``' (L may
    be 0). ``distance`` (m,) must arrive filled with +inf and ``predecessor_turn`` (m,) with -1; on return
    they hold the search tree. Returns the number of segments settled, or -1 when the goal cannot be reached.
    """
    keys, items, settled_flag, improved = search_arrays(distance.shape[0], graph.indices.shape[0], 0)
    distance[origin] = 0.0
    size = heap_push(keys, items, 0, 0.0, origin)
    settled = 0
    while size > 0:
        s = items[0]
        size = heap_pop(keys, items, size)
        if settled_flag[s]:
            continue  # a stale heap entry
        settled_flag[s] = True
        settled += 1
        if s == goal:
            return settled
        for e in range(relax(s, graph, distance, settled_flag, predecessor_turn, improved)):
            t = improved[e]
            h = _lower_bound(t, goal, circle, landmarks)
            size = heap_push(keys, items, size, distance[t] + h, t)
    return -1


@njit(cache=True, nogil=True)
def bound_to_set(
    s: int,
    floor: float,
    to_set_from: NDArray[np.float64],
    from_set_to: NDArray[np.float64],
    landmarks: Landmarks,
) -> float:
    """An admissible, consistent bound on min_j (d(s, t_j) + e_j) over a set of targets with end costs e:
    the larger of ``floor`` = min_j e_j and φ(s) + max_L max(A_L − α d(L, s), α d(s, L) − B_L), where
    A_L = ``to_set_from[L]`` = min_j (α d(L, t_j) + e_j − φ(t_j)) and B_L = ``from_set_to[L]`` =
    max_j (α d(t_j, L) − e_j + φ(t_j)) make ``_lower_bound``'s landmark terms hold for every j at once (a
    minimum, and a maximum, of consistent bounds is consistent); α and φ are the ``landmarks``' scale and shift."""
    from_landmark, to_landmark, landmark_scale, landmark_shift = landmarks
    n_landmarks = from_landmark.shape[1]
    if n_landmarks == 0:
        return floor
    alt = -np.inf
    for landmark in range(n_landmarks):
        ahead = to_set_from[landmark] - landmark_scale * from_landmark[s, landmark]
        if ahead > alt:
            alt = ahead
        behind = landmark_scale * to_landmark[s, landmark] - from_set_to[landmark]
        if behind > alt:
            alt = behind
    return max(floor, landmark_shift[s] + alt)


@njit(cache=True, nogil=True)
def set_bounds(
    targets: NDArray[np.int64],
    end_cost: NDArray[np.float64],
    included: NDArray[np.bool_],
    landmarks: Landmarks,
    to_set_from: NDArray[np.float64],
    from_set_to: NDArray[np.float64],
) -> None:
    """Into ``to_set_from`` and ``from_set_to`` (L,): ``bound_to_set``'s A_L and B_L over the ``targets`` (q,)
    with end costs ``end_cost`` (q,) whose segment is ``included`` (m,) (the targets a search still aims at)."""
    from_landmark, to_landmark, landmark_scale, landmark_shift = landmarks
    to_set_from[:] = np.inf
    from_set_to[:] = -np.inf
    for i in range(targets.shape[0]):
        t = targets[i]
        if not included[t]:
            continue
        for landmark in range(from_landmark.shape[1]):
            ahead = landmark_scale * from_landmark[t, landmark] + end_cost[i] - landmark_shift[t]
            to_set_from[landmark] = min(to_set_from[landmark], ahead)
            behind = landmark_scale * to_landmark[t, landmark] - end_cost[i] + landmark_shift[t]
            from_set_to[landmark] = max(from_set_to[landmark], behind)


@njit(cache=True, nogil=True)
def cheapest_to_any(
    graph: Sparse,
    sources: NDArray[np.int64],
    start_cost: NDArray[np.float64],
    targets: NDArray[np.int64],
    end_cost: NDArray[np.float64],
    landmarks: Landmarks,
    distance: NDArray[np.float64],
    predecessor_turn: NDArray[np.int64],
) -> int:
    """A* from many ``sources`` (r,), each starting at its ``start_cost`` (any sign), over the turn graph (by
    rows, non-negative turn costs), to the cheapest total distance[t] + ``end_cost`` (any sign) over ``targets``
    (q,), guided by the ``landmarks`` (L may be 0: then it is Dijkstra) through ``bound_to_set``; it stops once
    the smallest key in the heap (distance + bound) cannot beat the best total found. ``distance`` (m,) must
    arrive filled with +inf and ``predecessor_turn`` (m,) with -1 (−1 stays at a start). Returns the index in
    ``targets`` of the best target, or -1 when none can be reached."""
    m = distance.shape[0]
    n_landmarks = landmarks.from_landmark.shape[1]
    keys, items, settled_flag, improved = search_arrays(m, graph.indices.shape[0], sources.shape[0])
    target_of = np.full(m, -1, dtype=np.int64)
    floor = np.inf
    for i in range(targets.shape[0]):
        t = targets[i]
        if target_of[t] < 0 or end_cost[i] < end_cost[target_of[t]]:
            target_of[t] = i
        floor = min(floor, end_cost[i])
    to_set_from = np.empty(n_landmarks)
    from_set_to = np.empty(n_landmarks)
    set_bounds(targets, end_cost, target_of >= 0, landmarks, to_set_from, from_set_to)
    size = 0
    for i in range(sources.shape[0]):
        s = sources[i]
        if start_cost[i] < distance[s]:
            distance[s] = start_cost[i]
            h = bound_to_set(s, floor, to_set_from, from_set_to, landmarks)
            size = heap_push(keys, items, size, start_cost[i] + h, s)
    remaining = 0
    for t in range(m):
        if target_of[t] >= 0:
            remaining += 1
    best, best_index = np.inf, -1
    while size > 0 and remaining > 0:
        if keys[0] >= best:
            break
        s = items[0]
        size = heap_pop(keys, items, size)
        if settled_flag[s]:
            continue  # a stale heap entry
        settled_flag[s] = True
        if target_of[s] >= 0:
            remaining -= 1
            total = distance[s] + end_cost[target_of[s]]
            if total < best:
                best, best_index = total, target_of[s]
        for e in range(relax(s, graph, distance, settled_flag, predecessor_turn, improved)):
            t = improved[e]
            h = bound_to_set(t, floor, to_set_from, from_set_to, landmarks)
            size = heap_push(keys, items, size, distance[t] + h, t)
    return best_index


@njit(cache=True, nogil=True)
def feasible_potential(graph: Sparse) -> tuple[NDArray[np.float64], bool]:
    """(m,) π with c(s→t) + π_s − π_t ≥ 0 on every turn of the turn graph (by rows, costs of any sign): shortest
    distances from a virtual source joined to every segment at cost 0, by queue-based label correction
    (Bellman–Ford that only rescans segments whose distance fell; on road networks with few negative costs this
    is a few passes, not m). Returns (π, False) if a cycle of negative cost exists (a segment corrected more
    than m times)."""
    turn_offsets, turn_targets, turn_cost = graph
    m = turn_offsets.shape[0] - 1
    distance = np.zeros(m)
    queue = np.arange(m, dtype=np.int64)  # a ring buffer holding each segment at most once
    queued = np.ones(m, dtype=np.bool_)
    corrections = np.zeros(m, dtype=np.int64)
    head, size = 0, m
    while size > 0:
        s = queue[head]
        head = (head + 1) % m
        size -= 1
        queued[s] = False
        d = distance[s]
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            t = turn_targets[j]
            nd = d + turn_cost[j]
            if nd < distance[t] - 1e-12 * (1.0 + abs(nd)):
                distance[t] = nd
                corrections[t] += 1
                if corrections[t] > m:
                    return distance, False
                if not queued[t]:
                    queue[(head + size) % m] = t
                    size += 1
                    queued[t] = True
    return distance, True
