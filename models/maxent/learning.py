"""Learning reward weights θ from observed trips: maximum likelihood in the MaxEnt path model.

For trips ζ_i from o_i to g_i the log-likelihood is Σ_i [θ·f̃_i + δ̃_i − log Z(o_i→g_i)] (δ̃: the
per-segment residuals the path collects when the graph carries them, ``models.maxent.residuals``), concave in θ,
with gradient f̃ − E[f] (seed Eq. 14: observed minus expected feature counts). ``MaxEntIRL`` maximises it
under a Gaussian prior (L2 toward ``prior``, in units of trips: strength λ counts as λ trips' worth of
evidence), optional L1 and an optional all-prices constraint, inside the convergence margin (certified
ρ(A) ≤ ``models.maxent.margin.MARGIN``, with a log barrier), by proximal Newton steps with the empirical Fisher
information (or L-BFGS for small samples). The trip data and likelihood live in ``models.maxent.likelihood``,
the hierarchy of population, group and user fits in ``models.maxent.hierarchy``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from models.errors import DivergentRewardError, ProcabError
from models.maxent.graph import TurnGraph
from models.maxent.likelihood import (
    TripData,
    TripPairs,
    check_margin,
    likelihood_terms,
    margin_start,
    mean_log_likelihood,
    pair_solves,
    trip_data,
    trip_log_likelihoods,
    trip_statistics,
)
from models.maxent.margin import (
    Barrier,
    PerronStarts,
    certify_shift,
    margin_barrier,
)
from models.maxent.optimize import MinimizeResult, minimize_lbfgs


class NotFittedError(ProcabError):
    """The estimator has not been fitted."""


class MaxEntIRL:
    """Maximum-entropy inverse optimal control on a turn graph (scikit-learn style).

    Hyperparameters:
      ``l2``: strength of the Gaussian prior N(prior, I/l2), in trips (0 disables it);
      ``prior``: (d,) its mean (default 0) — the group's θ when fitting a user, and so on;
      ``l1``: L1 penalty on θ per trip (toward 0, for sparse weights);
      ``prices``: constrain every weight to be a price, θ ≤ 0 (every feature is ≥ 0);
      ``max_iter``, ``tol``: iteration budget and tolerance on the (per-trip) gradient;
      ``warm_start``: start from the previous ``theta_``;
      ``method``: ``"fisher"`` (Newton steps with the empirical Fisher information: few iterations when
      trips far outnumber features), ``"lbfgs"`` (better with few trips, where the prior dominates), or
      ``"auto"`` (Fisher from 4 trips per feature up, and whenever L1 is on).
    Learned: ``theta_``, ``n_iter_``, ``converged_``, ``log_likelihood_`` (training mean), ``feature_names_``.
    """

    theta_: NDArray[np.float64]
    n_iter_: int
    converged_: bool
    log_likelihood_: float
    feature_names_: tuple[str, ...]

    def __init__(
        self,
        *,
        l2: float = 1.0,
        prior: NDArray[np.float64] | None = None,
        l1: float = 0.0,
        prices: bool = False,
        max_iter: int = 200,
        tol: float = 1e-4,
        warm_start: bool = False,
        method: str = "auto",
    ) -> None:
        self.l2 = l2
        self.prior = prior
        self.l1 = l1
        self.prices = prices
        self.max_iter = max_iter
        self.tol = tol
        self.warm_start = warm_start
        self.method = method

    def fit(
        self,
        graph: TurnGraph,
        paths: Sequence[NDArray[np.integer]] | TripData,
        sample_weight: NDArray[np.float64] | None = None,
        *,
        progress: Callable[[int, float], None] | None = None,
    ) -> MaxEntIRL:
        """Fit θ to trips (segment paths, or prepared ``TripData``). ``progress(iteration, log_likelihood)``
        is called after each iteration with the penalised mean log-likelihood."""
        if self.l2 < 0 or self.l1 < 0:
            raise ValueError("l2 and l1 must be non-negative")
        trips = paths if isinstance(paths, TripData) else trip_data(graph, paths, sample_weight)
        d = graph.n_features
        prior = np.zeros(d) if self.prior is None else np.asarray(self.prior, dtype=np.float64)
        if prior.shape != (d,):
            raise ValueError(f"prior must have shape ({d},)")
        n = float(trips.weights.sum())
        if n <= 0:
            raise ValueError("the trips carry no weight")

        # With ``prices`` every weight is a price (θ ≤ 0 on features ≥ 0); either way the margin barrier keeps
        # every iterate inside the convergent family.
        upper = np.zeros(d) if self.prices else np.full(d, np.inf)
        start = self.theta_ if self.warm_start and hasattr(self, "theta_") else prior
        start = margin_start(graph, np.minimum(start, upper))
        method = self.method
        if method == "auto":  # the empirical Fisher needs many more trips than features to be a good Hessian
            method = "fisher" if trips.n_trips >= 4 * d or self.l1 > 0 else "lbfgs"
        if method == "fisher":
            result = fisher_scoring(
                graph, trips, start, prior, self.l2 / n, self.l1 / n, upper, self.max_iter, self.tol, progress
            )
        elif method == "lbfgs":
            if self.l1 > 0:
                raise ValueError("L1 needs method='fisher' (proximal Newton)")
            l2 = self.l2 / n
            starts: PerronStarts = {}

            def loss(theta: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
                found = _penalised(graph, theta, trips, prior, l2, starts)
                if found is None:
                    return math.inf, np.zeros(d)
                _adopt(starts, found)
                return -found.value, -found.gradient

            result = minimize_lbfgs(
                loss,
                start,
                upper=upper,
                max_iter=self.max_iter,
                gtol=self.tol,
                callback=None if progress is None else (lambda i, theta, f: progress(i, -f)),
            )
        else:
            raise ValueError(f"method must be 'auto', 'fisher' or 'lbfgs', not {self.method!r}")
        # Every iterate was inside the margin (exactly, by factorisation); certify the result all the same, and
        # should it ever be outside, one shift of the per-decision constant (ρ scales by e^shift) fixes it.
        theta_out = np.array(result.x, dtype=np.float64)
        shift = certify_shift(graph.network, graph.rewards(theta_out), ordering=graph.ordering)
        if shift < 0.0:
            theta_out[graph.feature_names.index("constant")] += shift
        self.theta_ = theta_out
        self.n_iter_ = result.n_iter
        self.converged_ = result.converged
        self.log_likelihood_ = mean_log_likelihood(graph, self.theta_, trips)[0]
        self.feature_names_ = graph.feature_names
        return self

    def _check_fitted(self) -> NDArray[np.float64]:
        if not hasattr(self, "theta_"):
            raise NotFittedError("this MaxEntIRL is not fitted yet: call fit() first")
        return self.theta_

    def score(self, graph: TurnGraph, paths: Sequence[NDArray[np.integer]] | TripData) -> float:
        """Mean log-likelihood of trips under the fitted weights."""
        theta = self._check_fitted()
        trips = paths if isinstance(paths, TripData) else trip_data(graph, paths)
        return mean_log_likelihood(graph, theta, trips)[0]


#: A fit has converged when a full Newton step is predicted to gain less than this times its gradient
#: tolerance (in mean log-likelihood per trip; 1e-5 at the default tolerance): the barrier's Perron vectors are
#: iterated, so its value is not exact to much better.
NEWTON_GAIN = 0.1
#: Fraction to the boundary: a step keeps at least this share of the slack left before the margin (as
#: interior point methods do), so iterates approach the margin geometrically and never stick to it.
KEEP_ROOM = 0.1
#: A line search halves the step at most this many times; within this slack of the margin a failed one means
#: the optimum lies on the margin.
HALVINGS = 8
ON_MARGIN = 1e-3


class _Penalised(NamedTuple):
    """J(θ) at one θ with what a Newton step needs: the gradient (d,), per-trip scores (n, d), and the margin
    barrier (``models.maxent.margin.Barrier``: its curvature, ∇ log ρ, slack and Perron vectors)."""

    value: float
    gradient: NDArray[np.float64]
    residuals: NDArray[np.float64]
    barrier: Barrier


def _penalised(
    graph: TurnGraph,
    theta: NDArray[np.float64],
    trips: TripData,
    prior: NDArray[np.float64],
    l2: float,
    starts: PerronStarts | None = None,
) -> _Penalised | None:
    """Smooth part of the objective, J(θ) = mean log-likelihood − ½ l2 ‖θ − prior‖² + the margin barrier
    (``models.maxent.margin.margin_barrier``, its power iterations begun from ``starts``), and what a Newton step
    needs; None outside the margin (ρ(A) not below ``MARGIN``, exactly), so no such θ is ever accepted."""
    rewards = graph.rewards(theta)
    barrier = margin_barrier(graph.ordering, graph.network, graph.features.values, rewards, starts=starts)
    if barrier is None:
        return None
    value, residuals = likelihood_terms(graph, theta, trips)
    if residuals is None or not math.isfinite(value):
        return None
    value += barrier.value - 0.5 * l2 * float(np.sum((theta - prior) ** 2))
    gradient = trips.weights @ residuals / trips.weights.sum() + barrier.gradient - l2 * (theta - prior)
    return _Penalised(value, gradient, residuals, barrier)


def _adopt(starts: PerronStarts, found: _Penalised) -> None:
    """Begin later evaluations' Perron iterations from an accepted θ's vectors (θ moves little per step)."""
    starts["right"], starts["left"] = found.barrier.found.right, found.barrier.found.left


def score_covariance(scores: NDArray[np.float64], weights: NDArray[np.float64]) -> NDArray[np.float64]:
    """(d, d) the weighted covariance of per-trip scores (n, d), weights (n,) summing to 1: the empirical
    Fisher information, centred (at a fitted θ the mean score is ~0; far from it the raw second moment is
    dominated by the mean and shrinks every step)."""
    mean = weights @ scores
    return np.asarray((scores * weights[:, None]).T @ scores - np.outer(mean, mean), dtype=np.float64)


def _newton_step(
    gradient: NDArray[np.float64],
    curvature: NDArray[np.float64],
    theta: NDArray[np.float64],
    l1: float,
    upper: NDArray[np.float64],
    sweeps: int = 200,
) -> NDArray[np.float64]:
    """Δ minimising −gᵀΔ + ½ ΔᵀHΔ + l1 ‖θ + Δ‖₁ subject to θ + Δ ≤ upper, by coordinate descent with
    soft-thresholding (the proximal Newton subproblem; d is small, so this costs nothing)."""
    bounded = np.isfinite(upper).any()
    if l1 == 0.0 and not bounded:
        return np.asarray(np.linalg.solve(curvature, gradient), dtype=np.float64)
    d = theta.shape[0]
    step = np.zeros(d)
    diagonal = np.diag(curvature)
    for _ in range(sweeps):
        largest = 0.0
        for k in range(d):
            c = -gradient[k] + curvature[k] @ step - diagonal[k] * step[k]
            x = theta[k] - c / diagonal[k]
            x = np.sign(x) * max(abs(x) - l1 / diagonal[k], 0.0)
            x = min(x, upper[k])
            change = x - theta[k] - step[k]
            step[k] = x - theta[k]
            largest = max(largest, abs(change))
        if largest <= 1e-12 * (1.0 + float(np.max(np.abs(theta)))):
            break
    return step


def _projected_gradient(
    gradient: NDArray[np.float64], theta: NDArray[np.float64], upper: NDArray[np.float64]
) -> NDArray:
    """The gradient with the components that push a weight held at its upper bound set to 0."""
    return np.where((theta >= upper) & (gradient > 0.0), 0.0, gradient)


def fisher_scoring(
    graph: TurnGraph,
    trips: TripData,
    theta: NDArray[np.float64],
    prior: NDArray[np.float64],
    l2: float,
    l1: float,
    upper: NDArray[np.float64],
    max_iter: int,
    tol: float,
    progress: Callable[[int, float], None] | None,
) -> MinimizeResult:
    """Maximise J(θ) − l1 ‖θ‖₁ by damped (proximal) Newton steps with the empirical Fisher information plus
    the margin barrier's curvature: H = Cov_i(s_i) − ∇²B + l2 I + λ I, s_i = f̃_i − E_i[f] (the scores'
    covariance, not their raw second moment, which far from the optimum is dominated by the mean score and
    shrinks every step). With d ≈ 30 features the d×d subproblem is free.

    Two safeguards make it converge in tens of iterations from a poor start: Levenberg damping λ (divided by 3
    after a full step, doubled after a shortened one), which keeps rarely seen features from swinging from
    one extreme to the other; and the margin as a linearised constraint — a step may use at most half the
    slack left before the margin (∇ log ρ · Δ ≤ slack / 2 to first order: an SQP correction along H⁻¹∇ log ρ),
    and a step that keeps less than ``KEEP_ROOM`` of the slack is "too far", so iterates slide along the
    margin instead of sticking to it. A backtracking line search treats a θ outside the margin
    as "too far" too; ``upper`` bounds are kept exactly, L1 zeros are exact.

    Converged when the projected gradient's max-norm (per trip) is at most ``tol`` (without L1), or when
    the model's predicted gain for the (margin-constrained) step is below ``NEWTON_GAIN`` × ``tol`` (round-off with L1),
    or an iteration gains less than that (or 1e-9 of the objective), or no step keeps inside a margin that is within
    ``ON_MARGIN`` (the constrained optimum)."""
    d = theta.shape[0]
    weights = trips.weights / trips.weights.sum()
    starts: PerronStarts = {}  # the current iterate's Perron vectors: every trial's iterations begin there
    current = _penalised(graph, theta, trips, prior, l2, starts)
    evaluations = 1
    if current is None:
        raise DivergentRewardError("the starting weights are outside the convergence margin")
    _adopt(starts, current)
    value = current.value - l1 * float(np.sum(np.abs(theta)))
    damping: float | None = None
    for iteration in range(1, max_iter + 1):
        gradient = current.gradient
        if l1 == 0.0 and float(np.max(np.abs(_projected_gradient(gradient, theta, upper)))) <= tol:
            return MinimizeResult(theta, -value, iteration - 1, evaluations, True, "projected gradient below tol")
        curvature = score_covariance(current.residuals, weights) + current.barrier.curvature + (l2 + 1e-10) * np.eye(d)
        if damping is None:
            damping = 0.1 * float(np.trace(curvature)) / d
        damped = curvature + damping * np.eye(d)
        step = _newton_step(gradient, damped, theta, l1, upper)
        # The margin, linearised: log ρ(θ + Δ) ≈ log ρ(θ) + ∇ log ρ · Δ may use at most half the slack left.
        a = current.barrier.log_rho_gradient
        excess = float(a @ step) - 0.5 * current.barrier.slack
        if excess > 0.0:
            toward = np.linalg.solve(damped, a)
            step = np.minimum(theta + step - toward * excess / float(a @ toward), upper) - theta
        # Model decrease of the full objective: the line search asks for a share of it.
        decrease = float(gradient @ step) - l1 * (float(np.sum(np.abs(theta + step))) - float(np.sum(np.abs(theta))))
        if decrease <= (NEWTON_GAIN * tol if l1 == 0.0 else 1e-12 * max(abs(value), 1.0)):
            return MinimizeResult(theta, -value, iteration - 1, evaluations, True, "predicted gain below tolerance")
        accepted: tuple[NDArray[np.float64], float, _Penalised] | None = None
        length = 1.0
        for _ in range(HALVINGS):
            candidate = np.minimum(theta + length * step, upper)
            trial = _penalised(graph, candidate, trips, prior, l2, starts)
            evaluations += 1
            if trial is not None and trial.barrier.slack >= KEEP_ROOM * current.barrier.slack:
                trial_value = trial.value - l1 * float(np.sum(np.abs(candidate)))
                if math.isfinite(trial_value) and trial_value >= value + 1e-4 * length * decrease:
                    accepted = (candidate, trial_value, trial)
                    break
            length *= 0.5
        if accepted is None:
            # Against the margin, ρ is the largest of several nearly uncoupled cycles' roots, a kink the
            # Newton model does not see: no step along it stays inside. That is the constrained optimum.
            if current.barrier.slack <= ON_MARGIN:
                return MinimizeResult(theta, -value, iteration - 1, evaluations, True, "optimum on the margin")
            converged = decrease <= 1e-9 * max(abs(value), 1.0)
            return MinimizeResult(theta, -value, iteration - 1, evaluations, converged, "line search found no ascent")
        # While the model predicted the gain well, try twice the step (a cautious model far from the optimum).
        if length == 1.0 and accepted[1] - value >= 0.45 * decrease:
            for factor in (2.0, 4.0, 8.0, 16.0):
                candidate = np.minimum(theta + factor * step, upper)
                trial = _penalised(graph, candidate, trips, prior, l2, starts)
                evaluations += 1
                if trial is None or trial.barrier.slack < KEEP_ROOM * current.barrier.slack:
                    break
                trial_value = trial.value - l1 * float(np.sum(np.abs(candidate)))
                if not (math.isfinite(trial_value) and trial_value > accepted[1]):
                    break
                accepted = (candidate, trial_value, trial)
        improvement = accepted[1] - value
        damping = damping / 3.0 if length == 1.0 else damping * 2.0
        theta, value, current = accepted
        _adopt(starts, current)
        if progress is not None:
            progress(iteration, value)
        if improvement <= max(1e-9 * max(abs(value), 1.0), NEWTON_GAIN * tol if l1 == 0.0 else 0.0):
            return MinimizeResult(theta, -value, iteration, evaluations, True, "objective stopped improving")
    return MinimizeResult(theta, -value, max_iter, evaluations, False, "iteration budget spent")


__all__ = [
    "MaxEntIRL",
    "NotFittedError",
    "TripData",
    "TripPairs",
    "check_margin",
    "fisher_scoring",
    "margin_start",
    "mean_log_likelihood",
    "pair_solves",
    "score_covariance",
    "trip_data",
    "trip_log_likelihoods",
    "trip_statistics",
]  # fmt: skip
