"""Durations as the API serves them: a network's active learned travel times (``models.timing``), else its
posted speeds — per time band, with the fastest-route planner of that band built on first use."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from models.network.planning import Route, RoutePlanner, profile_turn_costs
from models.network.roads import RoadNetwork
from models.timing.durations import Pace, log_normal_parameters, log_normal_quantiles, prior_pace
from models.timing.incidents import CLOSED_SECONDS, IncidentEffect
from models.timing.model import TravelTimes
from models.timing.remaining import pace_posterior

#: the interval the API gives with a duration
LOW, HIGH = 0.1, 0.9


@dataclass(frozen=True)
class Duration:
    """A duration's mean and 10–90 % interval (None from posted speeds: they say nothing of the spread)."""

    mean_s: float
    interval_s: tuple[float, float] | None


@dataclass
class ServedTimes:
    """Durations for one network: ``model`` is the active learned one (``row_id``), or None (posted speeds)."""

    network: RoadNetwork
    posted_s: NDArray[np.float64]
    row_id: int | None = None
    model: TravelTimes | None = None
    posted_fastest: RoutePlanner | None = None
    effect: IncidentEffect | None = None  # incidents in force: slower and closed segments
    _fastest: dict[int, RoutePlanner] = field(default_factory=dict, repr=False)
    _moments: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict, repr=False)
    _columns: dict[int, NDArray[np.float64]] = field(default_factory=dict, repr=False)  # (m, 2) moments per band
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def source(self) -> str:
        return "posted" if self.model is None else "learned"

    def band(self, epoch_s: float) -> int | None:
        """The model's time band at ``epoch_s``, None from posted speeds."""
        return None if self.model is None else self.model.bands.band(epoch_s)

    def band_name(self, band: int | None) -> str | None:
        return None if self.model is None or band is None else self.model.bands.names[band]

    @property
    def incidents(self) -> bool:
        return self.effect is not None and not self.effect.empty

    def _slot(self, band: int | None) -> int:
        """The key of a band's cached arrays: −1 for posted speeds (or no band)."""
        return -1 if self.model is None or band is None else band

    def moments(self, band: int | None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(mean_s, variance_s2) (m,) of each whole segment in ``band`` (slowed by the incidents in force)."""
        slot = self._slot(band)
        found = self._moments.get(slot)
        if found is None:  # the model keeps its own per band; here the incidents' factors, once
            found = self._moments[slot] = self._compute_moments(band)
        return found

    def _compute_moments(self, band: int | None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if self.model is None or band is None:
            mean, var = self.posted_s, np.zeros_like(self.posted_s)
        else:
            mean, var = self.model.segment_moments(band)
        if self.incidents:
            assert self.effect is not None
            mean, var = mean * self.effect.factor, var * self.effect.factor**2
        return mean, var

    def fastest(self, band: int | None) -> RoutePlanner:
        """The fastest-route planner on the band's expected times (closed segments priced out)."""
        if (self.model is None or band is None) and not self.incidents:
            assert self.posted_fastest is not None
            return self.posted_fastest
        slot = self._slot(band)
        with self._lock:  # one build per band, whichever request asks first
            planner = self._fastest.get(slot)
            if planner is None:
                mean, _ = self.moments(band)
                costs = profile_turn_costs(self.network, "fastest", mean)
                if self.incidents:
                    assert self.effect is not None
                    closed = self.effect.closed[self.network.turn_targets]
                    costs = costs + np.where(closed, CLOSED_SECONDS, 0.0)
                # Incidents come and go: no landmarks of its own for a planner that may live minutes; the posted
                # speeds' planner lends its own, scaled to a lower bound on these costs.
                planner = RoutePlanner(self.network, costs, landmarks=0 if self.incidents else 12)
                if self.incidents and self.posted_fastest is not None:
                    planner.borrow_landmarks(self.posted_fastest)
                self._fastest[slot] = planner
            return planner

    def duration(self, mean_s: float, variance_s2: float) -> Duration:
        """A route's duration from the sums of its parts' means and variances."""
        if self.model is None:
            return Duration(mean_s, None)
        total, (low, high) = self.model.route(np.array([mean_s]), np.array([variance_s2]), (LOW, HIGH))
        return Duration(total, (float(low), float(high)))

    def trip_pace(self, elapsed_s: float, driven: NDArray[np.int64], band: int | None) -> Pace:
        """The trip's pace so far: ``elapsed_s`` spent driving the segments ``driven`` (the first and the
        current counted half); the prior pace when there is nothing to learn from (no time, no segment)."""
        if self.model is None or band is None:
            return Pace(0.0, 0.0)
        if driven.shape[0] == 0:
            return prior_pace(self.model.moments.tau2)
        mean, var = self.moments(band)
        share = np.ones(driven.shape[0])
        share[0] = share[-1] = 0.5
        expected = float((mean[driven] * share).sum())
        spread = float((var[driven] * share).sum())
        if expected <= 0:
            return prior_pace(self.model.moments.tau2)
        return pace_posterior(self.model.moments.tau2, elapsed_s, expected, spread / expected**2)

    def piece_pace(self, elapsed_s: float, driven: NDArray[np.int64], current: int, band: int | None) -> Pace:
        """The pace of a trip's current piece: ``elapsed_s`` from its first point to its last (NaN untimed: the
        prior pace) over its segments ``driven`` (just ``current`` when none is settled yet)."""
        return self.trip_pace(elapsed_s, driven if driven.shape[0] else np.array([current], dtype=np.int64), band)

    def remaining(
        self, planner: RoutePlanner, current: int, goals: list[int], band: int | None, pace: Pace
    ) -> dict[int, Duration]:
        """Each goal's remaining duration from segment ``current`` at ``pace`` (``remaining_sums`` then
        ``at_pace``: one search); goals out of reach are left out."""
        if not goals:
            return {}
        sums, _ = self.remaining_sums(planner, current, goals, band)
        return self.at_pace(current, goals, band, pace, sums)

    def remaining_sums(
        self, planner: RoutePlanner, current: int, goals: list[int], band: int | None, *, route_to: int | None = None
    ) -> tuple[NDArray[np.float64], Route | None]:
        """(q, 2) the band's summed means and variances over the segments after ``current`` on ``planner``'s
        cheapest route to each of the q ``goals`` (one search, guided towards them; NaN out of reach),
        and the cheapest route to ``route_to`` (one of the goals; None when not asked or out of reach) from the
        same search. What a remaining time depends on where the car is, not on its pace (a live trip keeps it
        while it stays on one segment); ``at_pace`` turns it into durations."""
        slot = self._slot(band)
        columns = self._columns.get(slot)
        if columns is None:
            columns = self._columns[slot] = np.column_stack(self.moments(band))
        return planner.sums_and_route(current, np.asarray(goals, dtype=np.int64), columns, route_to)

    def at_pace(
        self, current: int, goals: list[int], band: int | None, pace: Pace, sums: NDArray[np.float64]
    ) -> dict[int, Duration]:
        """Each goal's remaining duration at ``pace`` from its ``remaining_sums`` row (out of reach: left out)."""
        mean, var = self.moments(band)
        out: dict[int, Duration] = {}
        for goal, (m, v) in zip(goals, sums, strict=True):
            if not np.isfinite(m):
                continue
            if goal == current:
                out[goal] = Duration(0.0, (0.0, 0.0) if self.model is not None else None)
                continue
            m = max(float(m + 0.5 * (mean[current] - mean[goal])), 1.0)
            v = max(float(v + 0.5 * (var[current] - var[goal])), 0.0)
            if self.model is None:
                out[goal] = Duration(m, None)
                continue
            mu, sigma = log_normal_parameters(np.array([m]), np.array([v]), pace)
            low, high = log_normal_quantiles(mu, sigma, (LOW, HIGH))[0]
            out[goal] = Duration(float(np.exp(mu[0] + sigma[0] ** 2 / 2)), (float(low), float(high)))
        return out
