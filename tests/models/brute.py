"""Brute force on tiny graphs: enumerate every path whose weight exp(reward) is at least ``floor``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class EnumeratedPaths:
    paths: list[tuple[int, ...]]  # segment sequences, each starting at the origin
    turns: list[tuple[int, ...]]  # turn ids along each path
    weights: np.ndarray  # exp(sum of rewards) of each path
    omitted_bound: float  # upper bound on the total weight of all paths not enumerated


def enumerate_paths(network, rewards, origin, floor=1e-17) -> EnumeratedPaths:
    """Every path from ``origin`` (the empty one included) with weight >= floor, by depth-first search.

    The weight left out is bounded by (number of pruned extensions) * floor / (1 - q), where q < 1 is the
    largest row sum of exp(rewards): every continuation of a pruned prefix together weighs at most that.
    """
    weight_of_turn = np.exp(rewards)
    row_sums = np.add.reduceat(weight_of_turn, network.turn_offsets[:-1]) if network.n_turns else np.zeros(1)
    q = float(row_sums.max())
    assert q < 1.0, "brute force needs row sums of exp(reward) below 1"
    paths, turns, weights = [], [], []
    pruned = 0
    stack = [((origin,), (), 1.0)]
    while stack:
        path, path_turns, weight = stack.pop()
        paths.append(path)
        turns.append(path_turns)
        weights.append(weight)
        last = path[-1]
        for j in range(network.turn_offsets[last], network.turn_offsets[last + 1]):
            extended = weight * weight_of_turn[j]
            if extended >= floor:
                stack.append(((*path, int(network.turn_targets[j])), (*path_turns, j), extended))
            else:
                pruned += 1
    return EnumeratedPaths(paths, turns, np.array(weights), pruned * floor / (1.0 - q))
