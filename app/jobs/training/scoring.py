"""Held-out scoring of a run's weights rows: the certified spectral bound, the held-out log-likelihood and
the MAP route's match against the fastest route's (seed Table 2), run wherever the fits ran."""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.db import queries
from models.evaluation.scores import planned_route_matches
from models.maxent.graph import TurnGraph
from models.maxent.learning import trip_data, trip_log_likelihoods
from models.maxent.margin import PerronStarts, inverse_perron, spectral_radius_bound
from models.network.features import travel_time_s
from models.network.planning import RoutePlanner, profile_turn_costs

#: Perron vectors of the rows whose vectors start each held-out bound's iterations, per process
_STARTS: dict[bytes, PerronStarts] = {}
_STARTS_LOCK = threading.Lock()


def _perron_starts(graph: TurnGraph, theta: np.ndarray | None) -> PerronStarts | None:
    """Both Perron vectors at θ (the population's: every row of a run is near it), computed once per process."""
    if theta is None:
        return None
    key = np.asarray(theta, dtype=np.float64).tobytes()
    with _STARTS_LOCK:
        if key in _STARTS:
            return _STARTS[key]
    found = inverse_perron(graph.ordering, graph.network, graph.rewards(theta), 1.0)
    starts: PerronStarts | None = None if found is None else {"right": found.right, "left": found.left}
    if starts is not None:
        with _STARTS_LOCK:
            _STARTS.clear()  # one run's population at a time
            _STARTS[key] = starts
    return starts


@dataclass(frozen=True, eq=False)
class ScoreTask:
    """Held-out metrics of one fitted weights row, run wherever the fits ran (``GraphTask``)."""

    theta: np.ndarray
    paths: tuple[np.ndarray, ...]  # the row's held-out trips' matched segment paths
    fastest_match: tuple[float, ...]  # the fastest route's match on each, computed once for the run
    starts_from: np.ndarray | None = None  # θ whose Perron vectors start the bound's iterations

    def run(self, graph: TurnGraph) -> dict[str, Any]:
        """The certified bound on ρ(exp(θ·f)) (≤ ``models.maxent.margin.MARGIN`` for every row a fit writes), the
        mean held-out log-likelihood, and the MAP route's match against the fastest route's (seed Table 2)."""
        theta = self.theta
        starts = _perron_starts(graph, self.starts_from)
        starts = None if starts is None else dict(starts)  # the bound's iterations update their copy
        rewards = graph.rewards(theta)
        bound = spectral_radius_bound(graph.network, rewards, ordering=graph.ordering, starts=starts)
        if not self.paths:
            return {"spectral_radius_bound": bound, "held_out_trips": 0}
        data = trip_data(graph, list(self.paths))
        log_likelihood = trip_log_likelihoods(graph, theta, data)
        ours = planned_route_matches(RoutePlanner(graph.network, -rewards, landmarks=0), self.paths)
        return {
            "spectral_radius_bound": bound,
            "held_out_trips": len(self.paths),
            "held_out_log_likelihood": float(np.mean(log_likelihood)),
            "route_match": float(np.mean(ours)),
            "fastest_route_match": float(np.mean(self.fastest_match)),
            "share_route_match_90": float(np.mean(np.asarray(ours) >= 0.9)),
        }


def fastest_matches(graph: TurnGraph, trips: list[queries.TrainingTrip]) -> dict[int, float]:
    """Each held-out trip's fastest route's match (seed Table 2's baseline), by trip id."""
    planner = RoutePlanner(graph.network, profile_turn_costs(graph.network, "fastest", travel_time_s(graph.network)))
    matches = planned_route_matches(planner, [np.asarray(t.segment_path, dtype=np.int64) for t in trips])
    return {trip.trip_id: float(match) for trip, match in zip(trips, matches, strict=True)}
