"""Incidents as context (seed section 5.1: "accidents, construction, congestion"): closures and slowdowns that
change the served costs and durations at once, without retraining.

An incident set is reduced to two (m,) arrays per segment: closed, and a travel-time factor (the product of the
slowdowns on it). A closed segment's turns in cost ``CLOSED_COST`` more (in −log-probability units for the
MaxEnt rewards, in seconds for the fastest profile): so large that no route or destination goes through one
when any other way exists, finite so that the partition functions stay well defined. A slowdown multiplies the
segment's times, and — in the MaxEnt rewards — adds what the extra time costs under the weights' time weight
(θ_time × (factor − 1) × time, when the driver dislikes time at all).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

#: the extra cost of entering a closed segment: reward −700 is a turn probability of e^−700 ≈ 1e−304
CLOSED_REWARD = 700.0
#: the same for the fastest profile, in seconds (~11.6 days)
CLOSED_SECONDS = 1e6

KINDS = ("closed", "slow")


@dataclass(frozen=True, eq=False)
class IncidentEffect:
    """``closed`` (m,) bool and ``factor`` (m,) ≥ 1 per segment; ``key``: the incident ids, for caching."""

    key: tuple[int, ...]
    closed: NDArray[np.bool_]
    factor: NDArray[np.float64]

    @property
    def empty(self) -> bool:
        return not self.key


def incident_effect(n_segments: int, incidents: Iterable[tuple[int, str, float, Iterable[int]]]) -> IncidentEffect:
    """The effect of incidents (id, kind, factor, segments) on a network of ``n_segments``."""
    closed = np.zeros(n_segments, dtype=bool)
    factor = np.ones(n_segments)
    ids = []
    for incident_id, kind, slow, segments in incidents:
        hit = np.asarray(list(segments), dtype=np.int64)
        hit = hit[(hit >= 0) & (hit < n_segments)]
        if kind == "closed":
            closed[hit] = True
        elif kind == "slow":
            factor[hit] *= max(float(slow), 1.0)
        else:
            raise ValueError(f"unknown incident kind {kind!r}")
        ids.append(int(incident_id))
    return IncidentEffect(tuple(sorted(ids)), closed, factor)


def incident_rewards(
    rewards: NDArray[np.float64],
    turn_targets: NDArray[np.integer],
    effect: IncidentEffect,
    time_weight: float,
    time_feature: NDArray[np.float64],
) -> NDArray[np.float64]:
    """(k,) turn rewards with the incidents: ``rewards`` (k,) minus ``CLOSED_REWARD`` into closed segments, plus
    ``time_weight`` × (factor − 1) × ``time_feature`` (k,) into slowed ones when ``time_weight`` < 0."""
    out = np.array(rewards, dtype=np.float64)
    if time_weight < 0.0:
        out += time_weight * (effect.factor[turn_targets] - 1.0) * time_feature
    out[effect.closed[turn_targets]] -= CLOSED_REWARD
    return out
