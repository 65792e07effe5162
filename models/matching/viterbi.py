"""The matcher's compiled searches and Viterbi recursion: bounded route distances between candidates, one
Viterbi step, extending a layer, and gluing matched points into a connected path (one shared heap,
``models.kernels.heap``). Every search takes the road graph (``Roads``) and one reusable workspace
(``Workspace``) whole."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from models.kernels.heap import heap_pop, heap_push


class Roads(NamedTuple):
    """The road graph the matcher searches, by segment: ``turn_offsets`` (m + 1,) and ``turn_targets`` (k,)
    the turns out of each segment (CSR), ``length_m`` (m,) and ``end_xy`` (m, 2) each segment's end in the
    local metric projection."""

    turn_offsets: NDArray[np.int64]
    turn_targets: NDArray[np.int32]
    length_m: NDArray[np.float64]
    end_xy: NDArray[np.float64]


class Workspace(NamedTuple):
    """One reusable search workspace (allocating it per search costs more than searching): ``distance``,
    ``stamp``, ``tag`` and ``predecessor`` (m,), valid for a segment only where its stamp equals the current
    search's number ``generation[0]`` (each search takes the next one), and the heap's ``keys``/``items``
    (k + 1,). ``tag`` marks the target segments of ``route_row``; ``predecessor`` is ``route_path``'s tree."""

    distance: NDArray[np.float64]
    stamp: NDArray[np.int64]
    tag: NDArray[np.int64]
    predecessor: NDArray[np.int64]
    keys: NDArray[np.float64]
    items: NDArray[np.int64]
    generation: NDArray[np.int64]


def workspace(n_segments: int, n_turns: int) -> Workspace:
    """A fresh ``Workspace`` for a graph of ``n_segments`` segments and ``n_turns`` turns."""
    return Workspace(
        np.zeros(n_segments),
        np.zeros(n_segments, dtype=np.int64),
        np.zeros(n_segments, dtype=np.int64),
        np.zeros(n_segments, dtype=np.int64),
        np.empty(n_turns + 1),
        np.empty(n_turns + 1, dtype=np.int64),
        np.zeros(1, dtype=np.int64),
    )


class Candidates(NamedTuple):
    """A point's candidate positions (c,): ``segments``, ``offsets`` along them (m), ``xy`` (c, 2) the
    projected points, and ``score`` (a source layer's Viterbi scores, a new layer's emission log-likelihoods)."""

    segments: NDArray[np.int64]
    offsets: NDArray[np.float64]
    xy: NDArray[np.float64]
    score: NDArray[np.float64]


@njit(cache=True, nogil=True)
def lower_bound_to_targets(s: int, end_xy: NDArray[np.float64], target_xy: NDArray[np.float64]) -> float:
    """0.99 × straight-line metres from the end of segment s to the nearest target point: no drive is
    shorter (the 1 % absorbs the local projection's error against haversine lengths)."""
    best = np.inf
    for q in range(target_xy.shape[0]):
        d = np.sqrt((end_xy[s, 0] - target_xy[q, 0]) ** 2 + (end_xy[s, 1] - target_xy[q, 1]) ** 2)
        if d < best:
            best = d
    return 0.99 * best


TAGS = 1 << 16  # more candidates per point than a target tag can tell apart (``route_row``)


@njit(cache=True, nogil=True)
def route_row(
    roads: Roads,
    work: Workspace,
    source: int,
    source_offset: float,
    targets: Candidates,
    bound: float,
    backtrack: float,
    out: NDArray[np.float64],
) -> None:
    """Driving distances (into ``out`` (t,), +inf where none) from a position (segment, offset) to the
    ``targets``' positions: exact for every route that ends within ``bound`` of a target segment's start; a
    target on the source segment ahead of it, or behind it by at most ``backtrack`` metres (GPS drift while
    standing), is 0 m or the metres ahead, with no turn. One A* over segment ends, aimed at the nearest
    target point and stopped once every target is settled. ``work.tag`` holds generation × ``TAGS`` + q on
    target q's segment (a point's candidates are distinct segments, fewer than ``TAGS``), so a turn learns
    in O(1) whether it enters a target."""
    turn_offsets, turn_targets, length_m, end_xy = roads
    distance, stamp, target_of, keys, items = work.distance, work.stamp, work.tag, work.keys, work.items
    work.generation[0] += 1
    generation = work.generation[0]
    segments, offsets, target_xy = targets.segments, targets.offsets, targets.xy
    t_count = segments.shape[0]
    for j in range(t_count):
        target_of[segments[j]] = generation * TAGS + j
        out[j] = np.inf
        # Same segment, ahead of the start or drifted back a little: no turn needed.
        if segments[j] == source and offsets[j] >= source_offset - backtrack:
            out[j] = max(offsets[j] - source_offset, 0.0)
    # Segment ends farther than ``bound`` are not explored; a target is then reached from an explored end,
    # so a distance can exceed ``bound`` by up to its offset, and no key beyond this can improve one.
    horizon = bound + (np.max(offsets) if t_count else 0.0)
    # distance[s] = metres to the *end* of segment s.
    start = length_m[source] - source_offset
    if start > bound:
        return
    distance[source] = start
    stamp[source] = generation
    size = heap_push(keys, items, 0, start + lower_bound_to_targets(source, end_xy, target_xy), source)
    farthest = 0.0  # the largest distance found so far (+inf: a target not reached yet)
    for q in range(t_count):
        farthest = max(farthest, out[q])
    while size > 0:
        f = keys[0]
        s = items[0]
        size = heap_pop(keys, items, size)
        # Every target settled: no later way in can be shorter than the smallest key left.
        if f > horizon or f >= farthest:
            break
        d = f - lower_bound_to_targets(s, end_xy, target_xy)
        if d > distance[s] + 1e-9:
            continue  # a stale entry
        d = distance[s]
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            t = turn_targets[j]
            # Reaching a target segment: its start plus the target offset.
            tag = target_of[t] - generation * TAGS
            if 0 <= tag < t_count:
                candidate = d + offsets[tag]
                if candidate < out[tag]:
                    out[tag] = candidate
                    farthest = 0.0
                    for q in range(t_count):
                        if out[q] > farthest:
                            farthest = out[q]
            nd = d + length_m[t]
            if stamp[t] != generation or nd < distance[t]:
                stamp[t] = generation
                distance[t] = nd
                if nd <= bound:
                    size = heap_push(keys, items, size, nd + lower_bound_to_targets(t, end_xy, target_xy), t)


@njit(cache=True, nogil=True)
def viterbi_step(
    roads: Roads,
    work: Workspace,
    sources: Candidates,
    targets: Candidates,
    great_circle: float,
    bound: float,
    beta: float,
    backtrack: float,
    floor: NDArray[np.float64],
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.float64]]:
    """One Viterbi step: for each target candidate j (t,), the best source i (p,) by
    score[i] + log P(route i→j), with log P = −|route − great_circle| / β − log β (Newson & Krumm).

    Returns (best source (t,), its total, its log transition); a total that does not beat ``floor[j]``
    counts as none (−inf, source 0). Exact, but most searches are cut short: sources go best score first,
    and a source can only win target j with a route shorter than great_circle + β (score[i] − log β −
    best_j), so its search is bounded by the largest of these (and skipped when none is positive) —
    usually far below ``bound``."""
    p, t = sources.segments.shape[0], targets.segments.shape[0]
    source_score = sources.score
    log_beta = np.log(beta)
    best = np.zeros(t, dtype=np.int64)
    best_total = floor.copy()
    best_transition = np.full(t, -np.inf)
    won = np.zeros(t, dtype=np.bool_)
    row = np.empty(t)
    order = np.argsort(-source_score, kind="mergesort")
    for k in range(p):
        i = order[k]
        score = source_score[i]
        if score == -np.inf:
            break
        limit = -np.inf
        for j in range(t):
            slack = great_circle + beta * (score - log_beta - best_total[j])
            if slack > limit:
                limit = slack
        if limit < 0.0:
            continue
        route_row(roads, work, sources.segments[i], sources.offsets[i], targets, min(bound, limit), backtrack, row)
        for j in range(t):
            if row[j] == np.inf:
                continue
            transition = -abs(row[j] - great_circle) / beta - log_beta
            total = score + transition
            # Ties go to the lower source index, as an argmax over sources would.
            if total > best_total[j] or (total == best_total[j] and won[j] and i < best[j]):
                best_total[j] = total
                best[j] = i
                best_transition[j] = transition
                won[j] = True
    for j in range(t):
        if not won[j]:
            best_total[j] = -np.inf
    return best, best_total, best_transition


@njit(cache=True, nogil=True)
def extend_layer(
    roads: Roads,
    work: Workspace,
    previous: Candidates,
    before: Candidates,
    current: Candidates,
    great_circle: float,
    bound: float,
    great_circle_before: float,
    bound_before: float,
    beta: float,
    backtrack: float,
    outlier_log_penalty: float,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_], float, bool]:
    """``MapMatcher.step`` compiled: the ``current`` layer's (c,) scores (its ``score`` holds the emission
    log-likelihoods), back-pointers (−2: unreachable) and skip flags, the best log transition into it, and
    whether any candidate is reachable. The way in that skips the ``previous`` point comes from the
    ``before`` layer (empty: not considered) at ``outlier_log_penalty``."""
    c = current.segments.shape[0]
    best, best_score, transition = viterbi_step(
        roads, work, previous, current, great_circle, bound, beta, backtrack, np.full(c, -np.inf)
    )
    incoming = -np.inf
    for j in range(c):
        if transition[j] > incoming:
            incoming = transition[j]
    skip = np.zeros(c, dtype=np.bool_)
    if before.segments.shape[0] > 0:
        skip_best, skip_score, _ = viterbi_step(
            roads, work, before, current, great_circle_before, bound_before, beta, backtrack,
            best_score - outlier_log_penalty,
        )  # fmt: skip
        for j in range(c):
            if skip_score[j] + outlier_log_penalty > best_score[j]:
                skip[j] = True
                best[j] = skip_best[j]
                best_score[j] = skip_score[j] + outlier_log_penalty
    feasible = False
    score = np.empty(c)
    for j in range(c):
        if best_score[j] == -np.inf:
            score[j] = -np.inf
            best[j] = -2
            skip[j] = False
        else:
            feasible = True
            score[j] = current.score[j] + best_score[j]
    return score, best, skip, incoming, feasible


@njit(cache=True, nogil=True)
def route_path(roads: Roads, work: Workspace, source: int, target: int, bound: float) -> NDArray[np.int64]:
    """Segments strictly between ``source`` and ``target`` on the shortest way (by entered length), for
    gluing matched points into a connected path; empty if none within ``bound``."""
    turn_offsets, turn_targets, length_m = roads.turn_offsets, roads.turn_targets, roads.length_m
    distance, stamp, predecessor, keys, items = work.distance, work.stamp, work.predecessor, work.keys, work.items
    work.generation[0] += 1
    generation = work.generation[0]
    distance[source] = 0.0
    stamp[source] = generation
    predecessor[source] = -1
    size = heap_push(keys, items, 0, 0.0, source)
    found = False
    while size > 0:
        d = keys[0]
        s = items[0]
        size = heap_pop(keys, items, size)
        if d > distance[s]:
            continue
        if d > bound:
            break
        done = False
        for j in range(turn_offsets[s], turn_offsets[s + 1]):
            t = turn_targets[j]
            if t == target:
                predecessor_of_target = s
                found = True
                done = True
                break
            nd = d + length_m[t]
            if stamp[t] != generation or nd < distance[t]:
                stamp[t] = generation
                distance[t] = nd
                predecessor[t] = s
                size = heap_push(keys, items, size, nd, t)
        if done:
            break
    if not found:
        return np.zeros(0, dtype=np.int64)
    chain = []
    at = predecessor_of_target
    while at != source:
        chain.append(at)
        at = predecessor[at]
    out = np.empty(len(chain), dtype=np.int64)
    for i in range(len(chain)):
        out[i] = chain[len(chain) - 1 - i]
    return out


@njit(cache=True, nogil=True)
def glue_path(
    roads: Roads,
    work: Workspace,
    segments: NDArray[np.int64],
    offsets: NDArray[np.float64],
    xy: NDArray[np.float64],
    route_factor: float,
    route_slack: float,
    backtrack: float,
) -> NDArray[np.int64]:
    """The connected segment path through matched positions (segment, offset) of consecutive kept points
    (n,), with their local xy (n, 2): a point ahead on the same segment, or drifted back within
    ``backtrack`` metres, stays there; otherwise the shortest way from the last segment to the point's
    (``route_path``, bounded by ``route_factor`` × the points' distance + ``route_slack``)."""
    path = [np.int64(0)][:0]  # an empty, typed list
    for k in range(segments.shape[0]):
        segment = segments[k]
        if k == 0:
            path.append(segment)
            continue
        if segment == path[-1] and offsets[k] >= offsets[k - 1] - backtrack:
            continue
        gc = np.sqrt((xy[k, 0] - xy[k - 1, 0]) ** 2 + (xy[k, 1] - xy[k - 1, 1]) ** 2)
        for s in route_path(roads, work, int(path[-1]), int(segment), route_factor * gc + route_slack):
            path.append(s)
        path.append(segment)
    out = np.empty(len(path), dtype=np.int64)
    for i in range(len(path)):
        out[i] = path[i]
    return out
