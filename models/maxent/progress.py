"""How far the trip has come: the chance that it ends within the next stretch, and the best guess pulled
toward the car by that chance.

Eq. 15's posterior knows where the car is but not how much of its trip is behind it: near the end it still
spreads its mass over long continuations, and "the trip ends where the car is now" beats its best guess.

- ``TripProgress``: the survival of training trips' driven lengths, S(d) = P(L > d), and its hazard of ending
  within ``stretch_m`` more, h(d) = (S(d) − S(d + stretch)) / S(d) (Kaplan–Meier without censoring: every
  training trip ended).
- ``EndingSoon``: q(d) = P(the trip ends within ``stretch_m`` more | it has driven d), a logistic regression of
  that event on (log d, logit h(d)) over the training trips' prefixes at the scored fractions (the hazard
  weighs every metre of a trip alike; a prefix seen at 10 %…90 % of its trip does not), tabulated on a grid of
  driven lengths so that it is stored and served as a few numbers.
- ``pulled_guess``: the posterior's geometric median moved toward the car by q: car + (1 − q)(median − car).
- ``choose_ending``: the stretch chosen on held-out training trips — the shortest whose pulled guess does no
  worse than the current position at any fraction, with ``CONFIDENCE`` over a bootstrap of the held-out trips
  (a predictor that can always answer "here" should never do worse than "here"); the longer a stretch, the
  harder the pull, the safer near the end and the weaker early on.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from models.maxent.destinations import (
    DestinationTracker,
    FittedDestinationPrior,
    PriorChoice,
    SegmentIndex,
    evenly_spaced,
    held_out_ends,
    point_estimate,
)
from models.maxent.graph import TurnGraph
from models.maxent.learning import MaxEntIRL
from models.maxent.partition import PartitionSolver

#: the shares of a trip's length at which its destination is predicted and scored (seed Fig. 4)
TRIP_FRACTIONS: tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
#: driven lengths (m) at which q(d) is tabulated; interpolated in log d between them, held at the ends
DRIVEN_GRID_M: NDArray[np.float64] = np.geomspace(50.0, 200_000.0, 64)
#: stretches (m) ``choose_ending`` tries, shortest (weakest pull) first
STRETCH_CANDIDATES_M: tuple[float, ...] = (500.0, 750.0, 1000.0, 1250.0, 1500.0, 2000.0, 3000.0)
#: the confidence (over held-out trips, by bootstrap) with which the chosen pull never does worse than the current
#: position at any fraction
CONFIDENCE = 0.95


class TripProgress:
    """Ending-soon hazards from (n,) training trips' driven lengths ``lengths_m``."""

    def __init__(self, lengths_m: NDArray[np.float64], *, stretch_m: float = 500.0) -> None:
        if not stretch_m > 0.0:
            raise ValueError("stretch_m must be positive")
        self.lengths_m = np.sort(np.asarray(lengths_m, dtype=np.float64))
        self.stretch_m = float(stretch_m)

    def survival(self, driven_m: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """S(d): the share of training trips longer than ``driven_m`` (add-one smoothed: never 0); the
        shape of ``driven_m``."""
        n = self.lengths_m.shape[0]
        longer = n - np.searchsorted(self.lengths_m, np.asarray(driven_m, dtype=np.float64), side="right")
        return (longer + 1.0) / (n + 1.0)

    def ending_soon(self, driven_m: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """h(d) = P(L ≤ d + stretch | L > d), in [0, 1); the shape of ``driven_m``."""
        now = self.survival(driven_m)
        later = self.survival(np.asarray(driven_m, dtype=np.float64) + self.stretch_m)
        return np.maximum(0.0, (now - later) / now)


def prefix_end(length_m: NDArray[np.float64], path: NDArray[np.int64], fraction: float) -> int:
    """Index into ``path`` of the segment the driver is on after covering ``fraction`` of the trip's length
    (the first segment whose end reaches it). 0 ≤ index ≤ n − 1; fraction 0 gives the origin."""
    if not 0.0 <= fraction <= 1.0:
        raise ValueError("fraction must lie in [0, 1]")
    ends = np.cumsum(length_m[path])
    total = float(ends[-1])
    if fraction == 0.0 or total <= 0.0:
        return 0
    return int(min(np.searchsorted(ends, fraction * total - 1e-9), path.shape[0] - 1))


def prefixes(
    length_m: NDArray[np.float64], paths: Sequence[NDArray[np.int64]], fractions: Sequence[float] = TRIP_FRACTIONS
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(n · F,) driven and remaining lengths (m) of n paths seen up to each fraction (``prefix_end``: the
    driven length counts the whole current segment, as a live trip's matched path does), trip-major."""
    driven, remaining = [], []
    for path in paths:
        path = np.asarray(path, dtype=np.int64)
        ends = np.cumsum(length_m[path])
        for fraction in fractions:
            done = float(ends[prefix_end(length_m, path, fraction)])
            driven.append(done)
            remaining.append(float(ends[-1]) - done)
    return np.array(driven), np.array(remaining)


def _logit(p: NDArray[np.float64]) -> NDArray[np.float64]:
    p = np.clip(p, 1e-4, 1.0 - 1e-4)
    return np.log(p / (1.0 - p))


@dataclass(frozen=True)
class EndingSoon:
    """q(d) = P(the trip ends within ``stretch_m`` more | it has driven d metres), tabulated at
    ``DRIVEN_GRID_M`` (64,) as ``table``; ``held_out``: what ``choose_ending`` measured."""

    stretch_m: float
    table: tuple[float, ...]
    held_out: dict[str, float] = field(default_factory=dict, compare=False, hash=False)

    def __post_init__(self) -> None:
        values = np.asarray(self.table, dtype=np.float64)
        if not self.stretch_m > 0.0:
            raise ValueError("stretch_m must be positive")
        if values.shape != DRIVEN_GRID_M.shape or np.any(~np.isfinite(values)) or np.any((values < 0) | (values > 1)):
            raise ValueError(f"table must hold {DRIVEN_GRID_M.shape[0]} probabilities")

    def probability(self, driven_m: float | NDArray[np.float64]) -> NDArray[np.float64]:
        """q(d) for ``driven_m`` (any shape), in [0, 1]."""
        at = np.log(np.maximum(np.asarray(driven_m, dtype=np.float64), 1.0))
        return np.interp(at, np.log(DRIVEN_GRID_M), np.asarray(self.table, dtype=np.float64))

    @classmethod
    def fit(
        cls,
        length_m: NDArray[np.float64],
        paths: Sequence[NDArray[np.int64]],
        stretch_m: float,
        *,
        l2: float = 1e-3,
        held_out: dict[str, float] | None = None,
    ) -> EndingSoon:
        """Fit on (n_i,) training paths: every prefix at ``TRIP_FRACTIONS`` is a case, "ends within
        ``stretch_m``" its label, (1, log d, logit h(d)) its features (``TripProgress``'s hazard of the same
        stretch); penalised logistic regression (L-BFGS), then tabulated. No paths: q = 0 everywhere."""
        if not paths:
            return cls(float(stretch_m), tuple(np.zeros(DRIVEN_GRID_M.shape[0])), held_out or {})
        driven, remaining = prefixes(length_m, paths)
        totals = np.array([float(length_m[np.asarray(p, dtype=np.int64)].sum()) for p in paths])
        hazard = TripProgress(totals, stretch_m=stretch_m)

        def design(d: NDArray[np.float64]) -> NDArray[np.float64]:
            return np.column_stack([np.ones(d.shape[0]), np.log(np.maximum(d, 1.0)), _logit(hazard.ending_soon(d))])

        x, y = design(driven), (remaining <= stretch_m).astype(np.float64)
        scale = np.r_[1.0, x[:, 1:].std(axis=0) + 1e-9]
        z = x / scale

        def loss(w: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
            s = z @ w
            penalty = 0.5 * l2 * float(w[1:] @ w[1:])
            gradient = z.T @ (1.0 / (1.0 + np.exp(-s)) - y) / y.shape[0] + l2 * np.r_[0.0, w[1:]]
            return float(np.mean(np.logaddexp(0.0, s) - y * s)) + penalty, gradient

        w = minimize(loss, np.zeros(3), jac=True, method="L-BFGS-B").x
        table = 1.0 / (1.0 + np.exp(-(design(DRIVEN_GRID_M) / scale) @ w))
        return cls(float(stretch_m), tuple(float(v) for v in table), held_out or {})


def pulled_guess(
    car_xy: NDArray[np.float64], guess_xy: NDArray[np.float64], ending: float | NDArray[np.float64]
) -> NDArray[np.float64]:
    """(2,) or (k, 2): the best guess moved toward the car by the probability ``ending`` that the trip ends
    within the stretch: car + (1 − q)(guess − car)."""
    return car_xy + (1.0 - np.asarray(ending, dtype=np.float64))[..., None] * (guess_xy - car_xy)


@dataclass(frozen=True)
class GuessCases:
    """Held-out prefixes (k,): the trip each belongs to (0…n − 1), its trip fraction, driven length (m), and
    the car's, the posterior's best guess's and the true end's (k, 2) positions (local metres)."""

    trip: NDArray[np.int64]
    fraction: NDArray[np.float64]
    driven_m: NDArray[np.float64]
    car_xy: NDArray[np.float64]
    guess_xy: NDArray[np.float64]
    true_xy: NDArray[np.float64]

    def _sums(self, ending: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], list[float]]:
        """(n, F) per trip and fraction: the pulled guesses' errors and the current position's; the fractions."""
        pulled = pulled_guess(self.car_xy, self.guess_xy, ending)
        fractions = sorted({float(f) for f in self.fraction})
        column = np.searchsorted(np.array(fractions), self.fraction)
        n = int(self.trip.max()) + 1 if self.trip.size else 0
        error, current = np.zeros((n, len(fractions))), np.zeros((n, len(fractions)))
        np.add.at(error, (self.trip, column), np.hypot(*(pulled - self.true_xy).T))
        np.add.at(current, (self.trip, column), np.hypot(*(self.car_xy - self.true_xy).T))
        return error, current, fractions

    def ratios(self, ending: NDArray[np.float64]) -> dict[float, float]:
        """Per fraction: the mean error of the guesses pulled by (k,) ``ending`` over the current position's."""
        error, current, fractions = self._sums(ending)
        ratio = error.sum(axis=0) / np.maximum(current.sum(axis=0), 1e-9)
        return dict(zip(fractions, map(float, ratio), strict=True))

    def worst_bound(self, ending: NDArray[np.float64], *, draws: int = 400, seed: int = 0) -> tuple[float, float]:
        """The worst ratio over the fractions (``ratios``), and its ``CONFIDENCE`` upper bound: that quantile of
        the worst ratio over ``draws`` bootstrap resamples of the held-out trips (each trip with all its
        fractions)."""
        error, current, _ = self._sums(ending)
        if error.shape[0] == 0:
            return np.inf, np.inf
        worst = float((error.sum(axis=0) / np.maximum(current.sum(axis=0), 1e-9)).max())
        rng = np.random.default_rng(seed)
        counts = rng.multinomial(error.shape[0], np.full(error.shape[0], 1.0 / error.shape[0]), size=draws)
        resampled = (counts @ error) / np.maximum(counts @ current, 1e-9)  # (draws, F)
        return worst, float(np.quantile(resampled.max(axis=1), CONFIDENCE))


def guess_cases(
    length_m: NDArray[np.float64],
    xy: NDArray[np.float64],
    paths: Sequence[NDArray[np.int64]],
    guesses: Callable[[int, Hashable, NDArray[np.int64]], Sequence[NDArray[np.float64]]],
    users: Sequence[Hashable],
) -> GuessCases:
    """The ``GuessCases`` of (n_i,) held-out paths: ``guesses(i, user, currents)`` answers the (2,) best
    guess of path i's trip with the car on each of the (F,) segments ``currents`` (one per fraction)."""
    trip: list[int] = []
    fraction: list[float] = []
    driven: list[float] = []
    car: list[NDArray[np.float64]] = []
    guess: list[NDArray[np.float64]] = []
    true: list[NDArray[np.float64]] = []
    for i, (path, user) in enumerate(zip(paths, users, strict=True)):
        path = np.asarray(path, dtype=np.int64)
        ends = np.cumsum(length_m[path])
        at = np.array([prefix_end(length_m, path, f) for f in TRIP_FRACTIONS], dtype=np.int64)
        trip += [i] * len(at)
        fraction += list(TRIP_FRACTIONS)
        driven += [float(ends[k]) for k in at]
        car += [xy[path[k]] for k in at]
        guess += list(guesses(i, user, path[at]))
        true += [xy[path[-1]]] * len(at)
    arrays = (np.array(fraction), np.array(driven), np.array(car), np.array(guess), np.array(true))
    return GuessCases(np.array(trip, dtype=np.int64), *arrays)


def choose_ending(
    length_m: NDArray[np.float64],
    train_paths: Sequence[NDArray[np.int64]],
    held: GuessCases,
    *,
    candidates: Sequence[float] = STRETCH_CANDIDATES_M,
    final_paths: Sequence[NDArray[np.int64]] | None = None,
) -> EndingSoon:
    """The ``EndingSoon`` with the shortest stretch whose pulled guess, fitted on ``train_paths`` and scored on
    the ``held`` cases, does no worse than the current position at any fraction with ``CONFIDENCE``
    (``GuessCases.worst_bound`` ≤ 1), else the stretch with the lowest bound; refitted on ``final_paths``
    (default: ``train_paths``) with that stretch. ``held_out`` records every candidate's worst ratio and
    bound."""
    bounds: dict[float, tuple[float, float]] = {}
    for stretch in candidates:
        fitted = EndingSoon.fit(length_m, train_paths, stretch)
        bounds[stretch] = held.worst_bound(fitted.probability(held.driven_m))
    good = [s for s in candidates if bounds[s][1] <= 1.0]
    chosen = good[0] if good else min(candidates, key=lambda s: bounds[s][1])
    record = {f"worst_at_{s:g}_m": bounds[s][0] for s in candidates}
    record |= {f"bound_at_{s:g}_m": bounds[s][1] for s in candidates}
    return EndingSoon.fit(length_m, final_paths if final_paths is not None else train_paths, chosen, held_out=record)


def held_out_ending(
    graph: TurnGraph,
    paths: Sequence[NDArray[np.int64]],
    users: Sequence[Hashable],
    choice: PriorChoice,
    *,
    theta_start: NDArray[np.float64] | None = None,
    l2: float = 1.0,
    max_held: int = 400,
) -> EndingSoon:
    """``choose_ending`` on training trips in time order ((n_i,) paths and their drivers), as a training run
    serves them: every fourth trip held out (``held_out_ends``, at most ``max_held`` of them, evenly spaced);
    θ (features only, warm-started from ``theta_start``) fitted on the others on ``graph``, and their ends the
    prior (under ``choice``), so that the held-out posteriors are no better than a new trip's (with per-segment
    residuals fitted on the held-out paths themselves they would be, and the chosen pull too weak); the best
    guess is the posterior's geometric median; the chosen stretch is refitted on every trip. Fewer than 8
    trips: the shortest stretch, unchosen."""
    kept, held = held_out_ends(len(paths))
    held = held[evenly_spaced(held.shape[0], max_held)]
    network, length = graph.network, graph.network.length_m
    if held.shape[0] == 0:
        return EndingSoon.fit(length, paths, STRETCH_CANDIDATES_M[0])
    kept_paths = [np.asarray(paths[i], dtype=np.int64) for i in kept]
    irl = MaxEntIRL(l2=l2, warm_start=theta_start is not None)
    if theta_start is not None:
        irl.theta_ = np.asarray(theta_start, dtype=np.float64).copy()
    theta = irl.fit(graph, kept_paths).theta_
    solver = PartitionSolver(graph.ordering, graph.rewards(theta))
    index = SegmentIndex(network)
    prior = FittedDestinationPrior(network, index, kept_paths, [users[i] for i in kept], choice=choice)
    held_paths = [np.asarray(paths[i], dtype=np.int64) for i in held]

    def guesses(i: int, user: Hashable, currents: NDArray[np.int64]) -> list[NDArray[np.float64]]:
        origin = int(held_paths[i][0])
        tracker = DestinationTracker(solver, prior.for_trip(origin, user), origin)
        return [point_estimate(index.xy, tracker.probability(int(c)), cells=index.cells) for c in currents]

    cases = guess_cases(length, index.xy, held_paths, guesses, [users[i] for i in held])
    return choose_ending(length, kept_paths, cases, final_paths=paths)
