"""Matched paths cleaned of map-matching artefacts before learning.

GPS jitter at a stop or beside a junction makes a matched path step into a side street and straight back,
or go back and forth on one street: a U-turn onto the reverse segment that undoes the segment just entered.
A model learning from such paths learns that drivers like U-turns and short detours. ``clean_path`` removes
every one-segment spur — ``a, b, b̄, c`` where b → b̄ is a U-turn and a → c is a turn of the network — until
none is left (which also removes ``a, b, b̄, b, …`` back-and-forth runs); a U-turn that the path needs (no
turn a → c exists, e.g. at a dead end) is kept.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from models.network.roads import RoadNetwork


def _has_turn(network: RoadNetwork, source: int, target: int) -> bool:
    return bool(np.any(network.successors(source) == target))


def clean_path(network: RoadNetwork, path: NDArray[np.int64]) -> NDArray[np.int64]:
    """(n',) ``path`` (n,) without one-segment spurs (see the module); consecutive segments stay joined by
    turns, and the first and last segments are kept."""
    segments = [int(s) for s in path]
    is_u = network.turn_is_u
    changed = True
    while changed and len(segments) >= 4:
        changed = False
        i = 0
        while i + 3 < len(segments):
            a, b, b_back, c = segments[i : i + 4]
            span = network.successors(b)
            j = np.nonzero(span == b_back)[0]
            u_turn = j.size > 0 and bool(is_u[int(network.turn_offsets[b]) + int(j[0])])
            if u_turn and _has_turn(network, a, c):
                del segments[i + 1 : i + 3]
                changed = True
            else:
                i += 1
    return np.asarray(segments, dtype=np.int64)


def spur_count(network: RoadNetwork, path: NDArray[np.int64]) -> int:
    """How many segments ``clean_path`` would remove."""
    return int(path.shape[0] - clean_path(network, path).shape[0])
