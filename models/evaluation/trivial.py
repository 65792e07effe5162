"""The trivial destination answers every destination model must beat, behind the destination predictor
interface (``models.evaluation.predictors``). Both put all probability on one segment, so their top-1 and
probability-weighted errors are the same number.

- ``CurrentPosition``: "the trip ends where the car is now" — the segment reached so far.
- ``DeadReckoning``: the car keeps its current heading (over the last ``HEADING_M`` metres of the path) for
  the distance a trip that has come this far still goes on average — the mean residual route length of the
  training trips, E[L − D | L > D], times their straight-line-to-route ratio — and ends on the segment nearest
  that point.

(The trivial route answer, the fastest route, is ``models.evaluation.baselines.FixedCostRoutes.fastest``.)
"""

from __future__ import annotations

from collections.abc import Hashable

import numpy as np
from numpy.typing import NDArray

from models.evaluation.predictors import LabelledTrips
from models.maxent.destinations import SegmentIndex
from models.maxent.graph import TurnGraph

#: How far back along the path the heading is taken from (metres).
HEADING_M = 300.0


def _midpoint_length(length_m: NDArray[np.float64], path: NDArray[np.int64]) -> float:
    """Route length (m) from the middle of the first segment to the middle of the last: positions are
    segment midpoints (``SegmentIndex``), so lengths are measured between the same points."""
    return float(length_m[path].sum() - 0.5 * (length_m[path[0]] + length_m[path[-1]]))


def _point_mass(m: int, segment: int) -> NDArray[np.float64]:
    posterior = np.zeros(m)
    posterior[segment] = 1.0
    return posterior


class _CurrentPositionTrip:
    def __init__(self, m: int) -> None:
        self.m = m

    def posterior(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        return _point_mass(self.m, int(path[-1]))


class CurrentPosition:
    """P(g | trip so far) = 1 on the segment the car is on."""

    name = "Current position (trivial)"

    def __init__(self) -> None:
        self._m = 0

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        self._m = graph.network.n_segments

    def for_trip(self, origin: int, user: Hashable, group: Hashable) -> _CurrentPositionTrip:
        if not self._m:
            raise RuntimeError(f"{self.name} is not fitted")
        return _CurrentPositionTrip(self._m)


class _DeadReckoningTrip:
    def __init__(self, model: DeadReckoning) -> None:
        self.model = model

    def posterior(self, path: NDArray[np.int64]) -> NDArray[np.float64]:
        model = self.model
        assert model.index is not None and model.length_m is not None
        xy = model.index.xy
        along = np.cumsum(model.length_m[path])
        driven = _midpoint_length(model.length_m, path)
        # The heading: from the segment HEADING_M behind the current one (or the origin) to the current one.
        back = int(np.searchsorted(along, driven - HEADING_M))
        heading = xy[path[-1]] - xy[path[min(back, path.shape[0] - 1)]]
        norm = float(np.hypot(*heading))
        if norm <= 0.0:
            return _point_mass(xy.shape[0], int(path[-1]))
        ahead = model.remaining_m(driven) * model.straightness
        target = xy[path[-1]] + heading / norm * ahead
        _, nearest = model.index.tree.query(target)
        return _point_mass(xy.shape[0], int(nearest))


class DeadReckoning:
    """The car goes on along its current heading for the training trips' mean residual straight-line
    distance and stops there."""

    name = "Dead reckoning (trivial)"

    def __init__(self) -> None:
        self.index: SegmentIndex | None = None
        self.length_m: NDArray[np.float64] | None = None
        self.trip_lengths_m: NDArray[np.float64] = np.zeros(0)
        self.straightness = 1.0

    def fit(self, graph: TurnGraph, trips: LabelledTrips) -> None:
        self.index = SegmentIndex(graph.network)
        self.length_m = graph.network.length_m
        lengths = np.array([_midpoint_length(self.length_m, p) for p in trips.paths])
        crow = np.array([float(np.hypot(*(self.index.xy[p[-1]] - self.index.xy[p[0]]))) for p in trips.paths])
        self.trip_lengths_m = np.sort(lengths)
        total = float(lengths.sum())
        self.straightness = float(crow.sum()) / total if total > 0 else 1.0

    def remaining_m(self, driven_m: float) -> float:
        """E[L − D | L > D] over the training trips' route lengths L, for D = ``driven_m``; 0 past them all."""
        longer = self.trip_lengths_m[self.trip_lengths_m > driven_m]
        return float(longer.mean() - driven_m) if longer.size else 0.0

    def for_trip(self, origin: int, user: Hashable, group: Hashable) -> _DeadReckoningTrip:
        if self.index is None:
            raise RuntimeError(f"{self.name} is not fitted")
        return _DeadReckoningTrip(self)
