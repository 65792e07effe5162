"""``procab evaluate``'s trips: map-matched from GPS files or simulated from planted drivers, and split by time,
user or at random."""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Hashable, Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.evaluation.common import GENERATORS, POPULATIONS, SPLITS, EvaluationError, EvaluationTrip, OnProgress, Say
from app.matching import match_traces
from models.evaluation.drivers import planted_attribute_drivers, planted_drivers, simulate_trips
from models.evaluation.predictors import (
    LabelledTrips,
)
from models.matching.hmm import MatchResult, SegmentGeometryIndex
from models.matching.trace import Trace
from models.maxent.graph import TurnGraph
from models.network.roads import RoadNetwork
from models.timing.traversals import path_positions, plausible, trace_traversals


def trips_from_traces(
    network: RoadNetwork,
    traces: Sequence[Trace],
    *,
    group_by: str | None = None,
    workers: int | None = None,
    say: Say | None = None,
    on_progress: OnProgress | None = None,
) -> tuple[list[EvaluationTrip], dict[str, int]]:
    """Map-match traces and keep the longest matched piece of each (≥ 2 segments). A driver's group is their
    most frequent value of the trace tag ``group_by`` (e.g. Porto's CALL_TYPE), else everyone is in 'all'.
    ``on_progress`` hears of every matched trace."""
    say = say or (lambda message: None)
    if group_by is not None and traces and not any(group_by in trace.tags for trace in traces):
        known = sorted({key for trace in traces for key in trace.tags})
        raise EvaluationError(f"no trace has the tag {group_by!r} (tags: {', '.join(known) or 'none'})")
    say(f"matching {len(traces):,} traces onto {network.n_segments:,} segments")
    kept: list[tuple[Trace, NDArray[np.int64], tuple[Any, ...]]] = []
    unmatched = short = 0
    index = SegmentGeometryIndex(network)
    for k, (trace, matched) in enumerate(zip(traces, match_traces(network, traces, workers=workers), strict=True)):
        if on_progress is not None:
            on_progress((k + 1) / len(traces), f"matching ({k + 1}/{len(traces)} trips)")
        if not matched.pieces:
            unmatched += 1
        elif matched.segments.shape[0] < 2:
            short += 1
        else:
            kept.append((trace, matched.segments, _timing(network, index, trace, matched, len(kept))))
    votes: dict[str, Counter[str]] = {}
    for trace, _, _ in kept:
        user = trace.user or f"trip:{trace.trip}"
        votes.setdefault(user, Counter())[trace.tags.get(group_by or "", "")] += 1
    group_of = {user: (count.most_common(1)[0][0] or "none") if group_by else "all" for user, count in votes.items()}
    trips = []
    for trace, path, timing in kept:
        user = trace.user or f"trip:{trace.trip}"
        start = float(trace.points[0, 2]) if trace.n_points else math.nan
        trips.append(EvaluationTrip(trace.trip, path, user, group_of[user], start, *timing))
    stats = {"traces": len(traces), "matched": len(trips), "off_map": unmatched, "one_segment": short}
    say(f"matched {len(trips):,} trips ({unmatched:,} off the map, {short:,} on one segment)")
    return trips, stats


def _timing(
    network: RoadNetwork, index: SegmentGeometryIndex, trace: Trace, matched: MatchResult, number: int
) -> tuple[Any, ...]:
    """(times, positions along the longest piece, its whole segments' traversals), or Nones if untimed."""
    times = trace.points[:, 2]
    if not np.isfinite(times).all():
        return None, None, None
    piece = max(matched.pieces, key=lambda p: p.point_indices.shape[0])
    kept = piece.point_indices
    positions = path_positions(
        network.length_m, piece.segments, matched.point_segment[kept], matched.point_offset[kept]
    )
    xy = index.to_xy(trace.points[:, :2])
    found = trace_traversals(
        network.length_m, xy, times, [(piece.segments, kept)], matched.point_segment, matched.point_offset, trip=number
    )
    return times[kept], positions, found.subset(plausible(found, network.length_m))


def planted_trips(
    graph: TurnGraph,
    generator: str,
    seed: int,
    *,
    groups: int = 3,
    users_per_group: int = 6,
    trips_per_user: int = 40,
    group_spread: float = 0.35,
    user_spread: float = 0.35,
    population: str = "groups",
) -> tuple[list[EvaluationTrip], dict[Hashable, NDArray[np.float64]]]:
    """Trips of simulated drivers with known weights (``models.evaluation.drivers``): the trips and each driver's θ.
    Start times are the simulation order, one trip per driver per "day". ``population`` (``POPULATIONS``):
    "groups" — ``groups`` demographic groups, given to the models; "types" — ``groups`` latent types far apart
    (spread 1.2, drivers 0.05 around their type), their labels hidden (every trip's group is "default");
    "attributes" — ``groups × users_per_group`` drivers whose age and vehicle drive their weights, the
    attributes on every trip."""
    if generator not in GENERATORS:
        raise EvaluationError(f"unknown generator {generator!r}: use one of {', '.join(GENERATORS)}")
    if population not in POPULATIONS:
        raise EvaluationError(f"unknown population {population!r}: use one of {', '.join(POPULATIONS)}")
    rng = np.random.default_rng(seed)
    if population == "attributes":
        drivers = planted_attribute_drivers(graph, groups * users_per_group, rng)
    else:
        spreads = (1.2, 0.05) if population == "types" else (group_spread, user_spread)
        _, _, drivers = planted_drivers(
            graph, groups, users_per_group, rng, group_spread=spreads[0], user_spread=spreads[1]
        )
    simulated = simulate_trips(graph, drivers, trips_per_user, rng, generator=generator)
    attributes = {driver.user: driver.attributes or None for driver in drivers}
    trips = [
        EvaluationTrip(
            f"sim-{i}",
            t.segments,
            t.user,
            "default" if population == "types" else t.group,
            float(i % trips_per_user) * 86400.0 + i,
            attributes=attributes[t.user],
        )
        for i, t in enumerate(simulated)
        if t.segments.shape[0] >= 2
    ]
    return trips, {driver.user: driver.theta for driver in drivers}


def split_trips(
    trips: Sequence[EvaluationTrip], how: str, seed: int, test_share: float = 0.2
) -> tuple[NDArray, NDArray]:
    """(train, test) trip indices: ``time`` — the earliest (1 − test_share) by start time train;
    ``user`` — whole drivers, drawn at random, are tested until test_share of the trips is reached;
    ``random`` — a seeded shuffle."""
    n = len(trips)
    if n < 5:
        raise EvaluationError(f"{n} usable trips are too few to evaluate (need at least 5)")
    if not 0.0 < test_share < 1.0:
        raise EvaluationError("the test share must lie strictly between 0 and 1")
    n_test = max(1, round(test_share * n))
    rng = np.random.default_rng(seed)
    if how == "time":
        starts = np.array([t.start for t in trips])
        if np.isnan(starts).any():
            raise EvaluationError("a time split needs every trip's start time; use --split user or random")
        order = np.lexsort((np.arange(n), starts))
        return np.sort(order[: n - n_test]), np.sort(order[n - n_test :])
    if how == "random":
        order = rng.permutation(n)
        return np.sort(order[n_test:]), np.sort(order[:n_test])
    if how == "user":
        users = list(dict.fromkeys(t.user for t in trips))
        if len(users) < 2:
            raise EvaluationError("a user split needs at least 2 drivers")
        test_users: set[Hashable] = set()
        count = 0
        per_user = Counter(t.user for t in trips)
        for i in rng.permutation(len(users)):
            if count >= n_test or len(test_users) == len(users) - 1:
                break
            test_users.add(users[i])
            count += per_user[users[i]]
        test = np.array([i for i, t in enumerate(trips) if t.user in test_users], dtype=np.int64)
        train = np.array([i for i, t in enumerate(trips) if t.user not in test_users], dtype=np.int64)
        return train, test
    raise EvaluationError(f"unknown split {how!r}: use one of {', '.join(SPLITS)}")


def labelled(trips: Sequence[EvaluationTrip], index: Iterable[int]) -> LabelledTrips:
    chosen = [trips[i] for i in index]
    return LabelledTrips(
        [t.path for t in chosen], [t.user for t in chosen], [t.group for t in chosen], [t.start for t in chosen]
    )


# ---- models and scoring ----------------------------------------------------------------------------------
