"""Scoring trip durations from a partial trip (the ECML/PKDD 2015 challenge's other task): cut each test trip at a
share of its time, predict its total time, score by RMSLE, and check the remaining time's 10–90 % interval.

A trip's time is its matched piece's, first fix to last. The procab prediction: the destination posterior P(g | trip
so far), each goal's remaining route (the MAP route from the current segment, ``RoutePlanner.tree_sums``) timed by
the learned model in the band of the cut, scaled by the trip's pace so far (``models.timing.remaining``); total =
elapsed + remaining, combined over goals in log space (the point that minimises RMSLE); shifts of the log remaining
time (one for the total, one for the interval) and a widening of the interval are calibrated on cases from the
newest training trips (``Calibration``:
split-conformal). Its trivial rows: posted speeds instead of learned times; the training trips' geometric mean time (at
least the elapsed); the geometric mean of the training trips that lasted at least this long; elapsed × (1 +
remaining distance / distance done), with the remaining distance from the same posterior.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar

from models.network.planning import RoutePlanner
from models.timing.durations import log_normal_parameters, prior_pace
from models.timing.model import TravelTimes
from models.timing.remaining import mixture_quantiles, pace_posterior

#: goals kept per prediction: the most probable, up to this many, and at least this much of the mass
MAX_GOALS = 400
MIN_PROBABILITY = 1e-6

METHODS: tuple[str, ...] = (
    "procab (learned times, trip pace, destination posterior, calibrated)",
    "procab, not calibrated",
    "learned times, no pace update",
    "posted speeds, destination posterior",
    "elapsed × (1 + remaining / done distance)",
    "training trips' mean time (geometric, ≥ elapsed)",
    "training trips that lasted this long (geometric mean)",
)


@dataclass(frozen=True)
class DurationCase:
    """A trip cut at ``fraction`` of its time: the segments driven (``prefix``, origin first, the current one
    last), how much of the first and the current segment lie behind (``first_done``, ``current_done``, shares),
    elapsed and total seconds, metres driven, and the epoch second of the cut."""

    prefix: NDArray[np.int64]
    first_done: float
    current_done: float
    elapsed_s: float
    done_m: float
    total_s: float
    at_s: float
    fraction: float

    @property
    def current(self) -> int:
        return int(self.prefix[-1])


def cut_trip(
    path: NDArray[np.int64],
    length_m: NDArray[np.float64],
    times: NDArray[np.float64],
    positions: NDArray[np.float64],
    fraction: float,
) -> DurationCase | None:
    """The case of a trip along ``path`` (p,) whose fixes (n,) have ``times`` and ``positions`` (metres along
    the path, never decreasing) cut at ``fraction`` of its time; None when it is too short to cut."""
    keep = np.isfinite(times) & np.isfinite(positions)
    t, x = times[keep], positions[keep]
    if t.shape[0] < 3 or t[-1] - t[0] <= 0:
        return None
    at = t[0] + fraction * (t[-1] - t[0])
    here = float(np.interp(at, t, x))
    starts = np.concatenate([[0.0], np.cumsum(length_m[path])])
    k = int(np.clip(np.searchsorted(starts, here, side="right") - 1, 0, path.shape[0] - 1))
    first = int(np.clip(np.searchsorted(starts, x[0], side="right") - 1, 0, path.shape[0] - 1))
    if k <= first:
        return None  # still on the first segment: nothing to learn a pace from

    def share(k: int, at_m: float) -> float:
        """How much of the path's k-th segment lies behind ``at_m``."""
        return float(np.clip((at_m - starts[k]) / max(length_m[path[k]], 1e-9), 0.0, 1.0))

    return DurationCase(
        prefix=path[first : k + 1].astype(np.int64),
        first_done=share(first, x[0]),
        current_done=share(k, here),
        elapsed_s=float(at - t[0]),
        done_m=float(here - x[0]),
        total_s=float(t[-1] - t[0]),
        at_s=float(at),
        fraction=fraction,
    )


def driven_moments(case: DurationCase, mean: NDArray, var: NDArray) -> tuple[float, float]:
    """(M, Σ variances) of the part already driven: the rest of the first segment, the whole ones, the
    driven share of the current one."""
    share = np.ones(case.prefix.shape[0])
    share[0] -= case.first_done
    share[-1] = case.current_done if case.prefix.shape[0] > 1 else case.current_done - case.first_done
    share = np.clip(share, 0.0, 1.0)
    return float((mean[case.prefix] * share).sum()), float((var[case.prefix] * share).sum())


def remaining_by_goal(planner: RoutePlanner, case: DurationCase, columns: NDArray[np.float64]) -> NDArray[np.float64]:
    """(m, c) for every goal segment: the sums of ``columns`` (m, c) (seconds, variances, metres, …) over the
    rest of the current segment, the MAP route's segments after it and half of the goal's (where on it a trip
    ends is unknown); at least 1 (0 in the second column: a variance). NaN for goals out of reach."""
    x = case.current
    out = planner.tree_sums(x, columns)
    out += (1.0 - case.current_done) * columns[x] - 0.5 * columns
    floor = np.ones(columns.shape[1])
    floor[1] = 0.0
    return np.maximum(out, floor)


@dataclass
class DurationScores:
    """Per case: the truth and each method's predicted total; the procab remaining-time interval."""

    total_s: list[float] = field(default_factory=list)
    elapsed_s: list[float] = field(default_factory=list)
    predicted: dict[str, list[float]] = field(default_factory=lambda: {name: [] for name in METHODS})
    interval: list[tuple[float, float]] = field(default_factory=list)

    def rmsle(self, name: str) -> float:
        truth, guess = np.asarray(self.total_s), np.asarray(self.predicted[name])
        return float(np.sqrt(np.mean((np.log1p(guess) - np.log1p(truth)) ** 2)))

    def coverage(self) -> float:
        remaining = np.asarray(self.total_s) - np.asarray(self.elapsed_s)
        low, high = np.asarray(self.interval).T
        return float(np.mean((low <= remaining) & (remaining <= high)))


def _goals(posterior: NDArray[np.float64], reachable: NDArray[np.bool_]) -> NDArray[np.int64]:
    p = np.where(reachable, posterior, 0.0)
    top = np.argsort(-p)[:MAX_GOALS]
    return top[p[top] >= MIN_PROBABILITY]


@dataclass(frozen=True)
class CasePrediction:
    """What every method needs of one case: the goals' weights (g,), procab's log-normal remaining times
    (``mu``, ``sigma`` with the trip's pace; ``mu_prior`` without it), posted-speed remaining times, the
    expected remaining metres, and the trivial rows' totals."""

    elapsed_s: float
    weights: NDArray[np.float64]
    mu: NDArray[np.float64]
    sigma: NDArray[np.float64]
    mu_prior: NDArray[np.float64]
    log_posted: NDArray[np.float64]
    distance_ratio_s: float
    geometric_s: float
    longer_s: float

    def median_remaining(self, shift: float = 0.0) -> float:
        return float(mixture_quantiles(self.weights, self.mu + shift, self.sigma, (0.5,))[0])

    def total(self, mu: NDArray[np.float64]) -> float:
        """The total that minimises the expected squared log error: exp E[log(1 + elapsed + remaining)] − 1."""
        return float(np.expm1(np.sum(self.weights * np.log1p(self.elapsed_s + np.exp(mu)))))


def predict_case(
    case: DurationCase,
    posterior: NDArray[np.float64],
    planner: RoutePlanner,
    model: TravelTimes,
    posted_s: NDArray[np.float64],
    length_m: NDArray[np.float64],
    training_totals_s: NDArray[np.float64],
) -> CasePrediction:
    """Everything the methods (``METHODS``) predict for ``case`` (module docstring)."""
    mean, var = model.segment_moments(max(model.bands.band(case.at_s), 0))
    learned = remaining_by_goal(planner, case, np.column_stack([mean, var, length_m, posted_s]))
    goals = _goals(posterior, np.isfinite(learned[:, 0]))
    if goals.shape[0] == 0:
        goals = np.array([case.current])
        learned[case.current] = [1.0, 0.0, 1.0, 1.0]
    w = posterior[goals] / posterior[goals].sum()
    driven_mean, driven_var = driven_moments(case, mean, var)
    pace = pace_posterior(model.moments.tau2, case.elapsed_s, driven_mean, driven_var / max(driven_mean, 1e-9) ** 2)
    e = case.elapsed_s
    mu, sigma = log_normal_parameters(learned[goals, 0], learned[goals, 1], pace)
    mu0, _ = log_normal_parameters(learned[goals, 0], learned[goals, 1], prior_pace(model.moments.tau2))
    posted_rem = learned[goals, 3]
    remaining_m = float(np.sum(w * learned[goals, 2]))
    longer = training_totals_s[training_totals_s >= e]
    return CasePrediction(
        elapsed_s=e,
        weights=w,
        mu=mu,
        sigma=sigma,
        mu_prior=mu0,
        log_posted=np.log(posted_rem),
        distance_ratio_s=e * (1.0 + remaining_m / max(case.done_m, 1.0)),
        geometric_s=max(float(np.exp(np.mean(np.log(training_totals_s)))), e),
        longer_s=float(np.exp(np.mean(np.log(longer)))) if longer.shape[0] else e,
    )


@dataclass(frozen=True)
class Calibration:
    """A shift of procab's log remaining times and a widening of its 10–90 % interval (log space), both
    learned on calibration cases (split-conformal: the interval then covers ~80 % of exchangeable cases)."""

    shift: float = 0.0
    widen: float = 0.0
    #: the shift of the log remaining times that minimises the squared log error of the totals
    point_shift: float = 0.0

    @staticmethod
    def fit(predictions: list[CasePrediction], remaining_s: NDArray[np.float64], level: float = 0.8) -> Calibration:
        if not predictions:
            return Calibration()
        y = np.log(np.maximum(remaining_s, 1.0))
        shift = float(np.median(y - np.log([p.median_remaining() for p in predictions])))
        totals = np.log1p(remaining_s + np.array([p.elapsed_s for p in predictions]))

        def loss(at: float) -> float:
            return float(
                np.mean([(np.log1p(p.total(p.mu + at)) - t) ** 2 for p, t in zip(predictions, totals, strict=True)])
            )

        point_shift = float(minimize_scalar(loss, bounds=(-2.0, 4.0), method="bounded").x)
        low, high = np.log(
            np.array([mixture_quantiles(p.weights, p.mu + shift, p.sigma, (0.1, 0.9)) for p in predictions])
        ).T
        error = np.maximum(low - y, y - high)
        n = error.shape[0]
        widen = float(np.quantile(error, min(level * (1.0 + 1.0 / n), 1.0)))
        return Calibration(shift, widen, point_shift)

    def interval(self, prediction: CasePrediction) -> tuple[float, float]:
        low, high = mixture_quantiles(prediction.weights, prediction.mu + self.shift, prediction.sigma, (0.1, 0.9))
        return float(low * np.exp(-self.widen)), float(high * np.exp(self.widen))


def record(scores: DurationScores, case: DurationCase, prediction: CasePrediction, calibration: Calibration) -> None:
    """Add ``case``'s truth, every method's total and procab's calibrated interval to ``scores``."""
    p = prediction
    totals = (
        p.total(p.mu + calibration.point_shift),
        p.total(p.mu),
        p.total(p.mu_prior),
        p.total(p.log_posted),
        p.distance_ratio_s,
        p.geometric_s,
        p.longer_s,
    )
    scores.total_s.append(case.total_s)
    scores.elapsed_s.append(case.elapsed_s)
    for name, value in zip(METHODS, totals, strict=True):
        scores.predicted[name].append(float(value))
    scores.interval.append(calibration.interval(p))
