"""Scoring route and destination predictors on test trips (the numbers behind seed Tables 2–3 and Fig. 4).

Per test trip, a route predictor is asked for the trip's route (scored by ``route_match``), the
log-probability of the true path (probabilistic models only) and, at every decision point of the true path,
its most likely next segment given the path so far and the goal (turn accuracy). A destination predictor is
shown the first 10 %, 20 %, …, 90 % of the trip (by length) and scored by the distance from its top place,
from its best single point (the posterior's geometric median, ``point_estimate``), and its
probability-weighted distance, to the true end. Per-trip numbers are kept so that any subset (e.g.
users with many trips) can be summarised.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from models.evaluation.metrics import (
    TRIP_FRACTIONS,
    decision_steps,
    destination_errors_km,
    mean_log_probability,
    prefix_end,
    route_match,
    share_at_least,
)
from models.evaluation.predictors import DestinationPredictor, LabelledTrips, RoutePredictor
from models.maxent.destinations import SegmentIndex, places, point_estimate
from models.maxent.graph import TurnGraph
from models.network.planning import NoRouteError, RoutePlanner

Progress = Callable[[int, int], None]

#: radii (m) around the best single point at which the posterior's own mass is checked against how often the
#: trip really ends there (calibration)
CALIBRATION_RADII_M: tuple[float, ...] = (300.0, 1000.0)


@dataclass(frozen=True)
class RouteScores:
    """Per test trip (n,): route match, log P(true path) (NaN if not probabilistic), decisions and how many
    of them the model's most likely next segment got right."""

    name: str
    probabilistic: bool
    match: NDArray[np.float64]
    log_probability: NDArray[np.float64]
    decisions: NDArray[np.int64]
    correct_turns: NDArray[np.int64]
    no_route: int = 0

    def summary(self, subset: NDArray[np.bool_] | None = None) -> dict[str, float]:
        """Mean route match, share ≥ 90 %, mean log-probability (NaN if none) and turn accuracy (pooled over
        decisions) over all trips or a boolean ``subset``."""
        keep = np.ones(self.match.shape[0], dtype=bool) if subset is None else subset
        decisions = int(self.decisions[keep].sum())
        return {
            "trips": int(keep.sum()),
            "matching": float(self.match[keep].mean()) if keep.any() else float("nan"),
            "match_90": share_at_least(self.match[keep], 0.9),
            "log_probability": mean_log_probability(self.log_probability[keep]) if self.probabilistic else float("nan"),
            "turn_accuracy": float(self.correct_turns[keep].sum()) / decisions if decisions else float("nan"),
        }


def planned_route_matches(planner: RoutePlanner, paths: Sequence[NDArray[np.int64]]) -> NDArray[np.float64]:
    """(n,) the route match (seed Table 2) of ``planner``'s cheapest route between each path's first and last
    segments; 0 where it has no route."""
    length = planner.network.length_m
    out = np.zeros(len(paths))
    for i, path in enumerate(paths):
        path = np.asarray(path, dtype=np.int64)
        try:
            out[i] = route_match(length, path, planner.route(int(path[0]), int(path[-1])).segments)
        except NoRouteError:
            out[i] = 0.0
    return out


def score_routes(
    graph: TurnGraph, predictor: RoutePredictor, trips: LabelledTrips, *, progress: Progress | None = None
) -> RouteScores:
    """Score a fitted route predictor on test trips (each of ≥ 2 segments). A trip the model finds no route
    for scores a match of 0 (counted in ``no_route``)."""
    network = graph.network
    n = len(trips)
    match = np.zeros(n)
    log_probability = np.full(n, np.nan)
    decisions = np.zeros(n, dtype=np.int64)
    correct = np.zeros(n, dtype=np.int64)
    no_route = 0
    for i, (path, user, group) in enumerate(zip(trips.paths, trips.users, trips.groups, strict=True)):
        path = np.asarray(path, dtype=np.int64)
        view = predictor.for_trip(int(path[0]), int(path[-1]), user, group)
        try:
            match[i] = route_match(network.length_m, path, view.route())
        except NoRouteError:
            no_route += 1
        if predictor.probabilistic:
            log_probability[i] = view.log_probability(path)
        steps = decision_steps(network.turn_offsets, path)
        decisions[i] = steps.shape[0]
        for step in steps:
            start = int(network.turn_offsets[path[step]])
            best = int(np.argmax(view.turn_scores(path, int(step))))
            correct[i] += int(network.turn_targets[start + best] == path[step + 1])
        if progress is not None:
            progress(i + 1, n)
    return RouteScores(predictor.name, predictor.probabilistic, match, log_probability, decisions, correct, no_route)


@dataclass(frozen=True)
class DestinationScores:
    """(n, F) destination errors in km at each trip fraction: from the top place, from the best single point
    (the guess that minimises the expected distance; a model may pull it, ``best_point``) and
    probability-weighted; and the posterior's mass near the best point, for calibration."""

    name: str
    fractions: tuple[float, ...]
    top1_km: NDArray[np.float64]
    expected_km: NDArray[np.float64]
    point_km: NDArray[np.float64]
    #: (n, F, R) the posterior's mass within each of ``CALIBRATION_RADII_M`` of the best single point
    mass_near_point: NDArray[np.float64]
    #: (n,) decisions along each test path, and how many of them the model's most likely next turn got right
    #: with the destination unknown (0 and 0 for a model that does not predict turns)
    decisions: NDArray[np.int64] | None = None
    correct_turns: NDArray[np.int64] | None = None

    def summary(self, subset: NDArray[np.bool_] | None = None) -> dict[str, Any]:
        """Per fraction, over all trips or a boolean ``subset``: the mean errors, the shares of trips whose
        top place lies within 0.5 km and 1 km of the true end, and the calibration: per radius the
        posterior's mean mass within it of the best point against the share of trips that end there."""
        keep = np.ones(self.top1_km.shape[0], dtype=bool) if subset is None else subset
        top1, point = self.top1_km[keep], self.point_km[keep]
        return {
            "fractions": list(self.fractions),
            "top1_km": [float(v) for v in top1.mean(axis=0)],
            "expected_km": [float(v) for v in self.expected_km[keep].mean(axis=0)],
            "point_km": [float(v) for v in point.mean(axis=0)],
            "top1_within_0.5km": [float(v) for v in (top1 <= 0.5).mean(axis=0)],
            "top1_within_1km": [float(v) for v in (top1 <= 1.0).mean(axis=0)],
            "turn_accuracy": _turn_accuracy(self.decisions, self.correct_turns, keep),
            "calibration": {
                f"{radius:g}": {
                    "predicted": [float(v) for v in self.mass_near_point[keep][:, :, r].mean(axis=0)],
                    "observed": [float(v) for v in (point <= radius / 1000.0).mean(axis=0)],
                }
                for r, radius in enumerate(CALIBRATION_RADII_M)
            },
        }

    def reliability(self, r: int, bins: int = 10) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
        """(bins,) for radius ``CALIBRATION_RADII_M[r]``, pooled over fractions: the mean predicted mass, the
        share of trips that end within the radius of the best point, and the prefixes, per bin of equal width
        of predicted mass (NaN where a bin is empty)."""
        predicted = self.mass_near_point[:, :, r].ravel()
        hit = (self.point_km <= CALIBRATION_RADII_M[r] / 1000.0).ravel()
        which = np.minimum((predicted * bins).astype(np.int64), bins - 1)
        count = np.bincount(which, minlength=bins)
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = np.bincount(which, predicted, minlength=bins) / count
            share = np.bincount(which, hit.astype(np.float64), minlength=bins) / count
        return mean, share, count


def _turn_accuracy(
    decisions: NDArray[np.int64] | None, correct: NDArray[np.int64] | None, keep: NDArray[np.bool_]
) -> float | None:
    """Correct next turns over decisions, pooled over the kept trips; None when the model predicts no turns."""
    if decisions is None or correct is None or int(decisions[keep].sum()) == 0:
        return None
    return float(correct[keep].sum()) / float(decisions[keep].sum())


def score_destinations(
    graph: TurnGraph,
    index: SegmentIndex,
    predictor: DestinationPredictor,
    trips: LabelledTrips,
    *,
    fractions: tuple[float, ...] = TRIP_FRACTIONS,
    progress: Progress | None = None,
) -> DestinationScores:
    """Score a fitted destination predictor: at each fraction f of every test trip, the posterior given the
    path up to the segment reached after f of its length; top-1 is the most probable place (``places``), the
    point the posterior's geometric median."""
    length = graph.network.length_m
    n = len(trips)
    top1 = np.zeros((n, len(fractions)))
    expected = np.zeros((n, len(fractions)))
    point = np.zeros((n, len(fractions)))
    mass = np.zeros((n, len(fractions), len(CALIBRATION_RADII_M)))
    decisions, correct = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    for i, (path, user, group) in enumerate(zip(trips.paths, trips.users, trips.groups, strict=True)):
        path = np.asarray(path, dtype=np.int64)
        if getattr(predictor, "takes_start", False):  # a model of the trip's metadata: its start time too
            start = trips.starts[i] if trips.starts is not None else float("nan")
            view = predictor.for_trip(int(path[0]), user, group, start=start)  # type: ignore[call-arg]
        else:
            view = predictor.for_trip(int(path[0]), user, group)
        true_xy = index.xy[path[-1]]
        for c, fraction in enumerate(fractions):
            seen = path[: prefix_end(length, path, fraction) + 1]
            posterior = view.posterior(seen)
            top = places(index, posterior, 1)[0]
            top_xy = index.to_xy(np.array([[top.lon, top.lat]]))[0]
            top1[i, c], expected[i, c] = destination_errors_km(index.xy, posterior, top_xy, true_xy)
            guess = getattr(view, "best_point", None)  # a model with its own best guess (else the median)
            best = guess(seen, posterior) if guess else point_estimate(index.xy, posterior, cells=index.cells)
            point[i, c] = float(np.hypot(*(best - true_xy))) / 1000.0
            around = np.tile(best, (len(CALIBRATION_RADII_M), 1))
            for r, near in enumerate(index.tree.query_ball_point(around, CALIBRATION_RADII_M)):
                mass[i, c, r] = float(posterior[near].sum())
        next_turns = getattr(view, "next_turns", None)  # the next turn, destination unknown
        if next_turns is not None:
            for step in decision_steps(graph.network.turn_offsets, path):
                targets, chance = next_turns(path[: step + 1])
                decisions[i] += 1
                correct[i] += int(targets[int(np.argmax(chance))] == path[step + 1])
        if progress is not None:
            progress(i + 1, n)
    turns = decisions.sum() > 0
    return DestinationScores(
        predictor.name, tuple(fractions), top1, expected, point, mass, decisions if turns else None,
        correct if turns else None,
    )  # fmt: skip
