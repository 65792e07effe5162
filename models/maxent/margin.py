"""The convergence margin of the MaxEnt path model: how far A = exp(θ·f) on the turns is from divergence.

Z = (I − A)⁻¹ = Σ_n Aⁿ is finite exactly when the spectral radius ρ(A) < 1, and it is well-posed — paths do not
wander — only with a margin. Every θ the fit accepts has a *certified* ρ(A) < ``MARGIN``, by factorisation
(below); a stored bound is the Collatz–Wielandt bound ρ(A) ≤ max_s (A v)_s / v_s (valid for every v > 0) at
converged Perron vectors, or ρ̂ (1 + 1e-4) certified by factorisation; without an ordering, at a power
iteration's vector (``perron``). The fit treats any θ outside the margin as infeasible and adds the log
barrier μ log(log MARGIN − log ρ(θ)) (``margin_barrier``). log ρ(exp(θ·f)) is a convex function of θ (Kingman
1961: the spectral radius of a matrix of log-convex entries is log-convex), so the admissible set is convex and
the penalised likelihood stays a concave problem on it. Its gradient is the Perron sensitivity
∇ log ρ = Σ_turns u_s A_{s,t} v_t f_{s→t} / (uᵀ A v), with u and v the left and right Perron vectors.

Given the network's solver ordering there is an exact certificate as well: ρ(A) < c exactly when c I − A is
a non-singular M-matrix, which holds exactly when its LU factorisation without pivoting meets only positive
pivots — one sparse factorisation of I − A/c (``within``). Fits use it for feasibility (the Collatz–Wielandt
bound at a power-iteration vector converges slowly on road networks, whose Perron gap is small, and a loose
bound walls a fit off short of the margin); the same factor gives the Perron vectors by shift-and-invert
(``inverse_perron``).

A plain row-sum bound (‖A‖_∞ ≤ MARGIN) would be simpler, but on Porto it forces a per-decision cost that halves
the spectral radius (0.42) and costs most of the likelihood: ρ is set by a few cheap local cycles, not by the
busiest junction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models import kernels
from models.errors import DivergentRewardError
from models.maxent.partition import PartitionSolver, TurnGraphOrdering
from models.network.roads import RoadNetwork

#: Every weights row training writes has a certified ρ(A) ≤ MARGIN.
MARGIN = 0.95
#: Strength of the barrier, in units of the per-trip mean log-likelihood.
BARRIER = 1e-3
#: Power iterations allowed per estimate, and the relative change of the bound that ends them early.
MAX_ITERATIONS = 1000
BOUND_TOL = 1e-6
PATIENCE = 10
#: The share by which a fit steps inside the margin from a start on it.
SAFETY = 1e-3
#: Near the margin, a bound is refined for up to this many more iterations, ending after this many without gain.
REFINE_ITERATIONS = 20_000
REFINE_PATIENCE = 200
#: Perron vector entries are floored at this share of the largest, so v > 0 and the bound is valid.
FLOOR = 1e-300
#: A certificate by factorisation is asked for at the estimate times (1 + TIGHT).
TIGHT = 1e-4
#: Shift-and-invert iterations allowed, and the relative change of the estimate that ends them.
INVERSE_ITERATIONS = 60
INVERSE_TOL = 1e-7


@dataclass(frozen=True)
class Perron:
    """The spectral radius of A = exp(r): ``bound`` ≥ ρ(A) (certified), ``estimate`` ≈ ρ(A), and the left
    and right Perron vector estimates ``left``, ``right`` (m,), both > 0."""

    bound: float
    estimate: float
    left: NDArray[np.float64]
    right: NDArray[np.float64]


def turn_matrix(network: RoadNetwork, rewards: NDArray[np.float64]) -> sp.csr_matrix:
    """(m, m) A with A_{s,t} = exp(r_{s→t}) (parallel turns add)."""
    m = network.n_segments
    return sp.csr_matrix((np.exp(rewards), network.turn_targets, network.turn_offsets), shape=(m, m))


#: Perron vector estimates carried from one evaluation to the next within one fit (by side): consecutive θ
#: of a fit are close, so starting there takes a few iterations instead of hundreds. A fit owns its cache, so
#: results do not depend on what ran before; any v > 0 gives a valid bound, so a start is never wrong.
PerronStarts = dict[str, NDArray[np.float64]]


def _power(
    matrix: sp.csr_matrix, iterations: int, start: NDArray[np.float64] | None = None, *, patience: int | None = None
) -> tuple[float, float, NDArray[np.float64]]:
    """(Collatz–Wielandt upper bound, estimate, v) from power iterations on (A + I) / 2 (same Perron vector,
    no trouble with periodic graphs) from ``start`` (default v = 1, whose bound is the largest row sum);
    compiled."""
    n = matrix.shape[0]
    v = np.ones(n) if start is None or start.shape != (n,) else np.maximum(start, FLOOR)
    bound, estimate = kernels.power_bound(
        kernels.compressed(matrix),
        v,
        max(iterations, 1),
        BOUND_TOL,
        PATIENCE if patience is None else patience,
        FLOOR,
    )
    return float(bound), float(estimate), v


def _warm_power(
    matrix: sp.csr_matrix,
    side: str,
    iterations: int,
    starts: PerronStarts | None,
    margin: float = MARGIN,
    refine: bool = False,
) -> tuple[float, float, NDArray[np.float64]]:
    bound, estimate, v = _power(matrix, iterations, None if starts is None else starts.get(side))
    if refine and bound >= margin > estimate * (1.0 + 1e-4):
        # Near the margin a bound that stopped falling slowly may still be loose: refine from here, patiently.
        refined, estimate, v = _power(matrix, REFINE_ITERATIONS, v, patience=REFINE_PATIENCE)
        bound = min(bound, refined)
    if starts is not None:
        starts[side] = v.copy()
    return bound, estimate, v


def perron(
    network: RoadNetwork,
    rewards: NDArray[np.float64],
    *,
    iterations: int = MAX_ITERATIONS,
    starts: PerronStarts | None = None,
) -> Perron:
    """The certified bound, an estimate and both Perron vectors of A = exp(r) for rewards r (k,); ``starts``
    (updated) carries the vectors from the previous call of the same fit."""
    if rewards.size == 0:
        ones = np.ones(network.n_segments)
        return Perron(0.0, 0.0, ones, ones)
    matrix = turn_matrix(network, rewards)
    bound, estimate, right = _warm_power(matrix, "right", iterations, starts)
    _, _, left = _warm_power(matrix.T.tocsr(), "left", iterations, starts)
    return Perron(bound, estimate, left, right)


def inverse_perron(
    ordering: TurnGraphOrdering,
    network: RoadNetwork,
    rewards: NDArray[np.float64],
    c: float,
    *,
    starts: PerronStarts | None = None,
) -> Perron | None:
    """Both Perron vectors of A = exp(r) by shift-and-invert iteration with (I − A/c)⁻¹, whose dominant
    eigenvalue 1 / (1 − ρ/c) has the same vectors and converges at the rate (c − ρ) / (c − |λ₂|): fast exactly
    where the margin is near, where power iterations on A crawl. None when ρ ≥ c (the factorisation meets a
    non-positive pivot), else ``bound`` = min(c, Collatz–Wielandt at v) (certified: the factorisation proves
    ρ < c) and ``estimate`` = uᵀ A v / uᵀ v. ``starts`` (updated) carries the vectors between calls."""
    solver = _shifted_solver(ordering, rewards, c)
    if solver is None:
        return None
    m = network.n_segments
    matrix = turn_matrix(network, rewards)
    vectors = {}
    for side in ("right", "left"):
        start = None if starts is None else starts.get(side)
        vectors[side] = np.ones(m) if start is None or start.shape != (m,) else np.maximum(start, FLOOR)
    estimate = math.nan
    for _ in range(INVERSE_ITERATIONS):
        for side in ("right", "left"):
            x = solver.solve(vectors[side], transpose=side == "left")
            vectors[side] = np.maximum(x / x.max(), FLOOR)
        right, left = vectors["right"], vectors["left"]
        previous, estimate = estimate, float(left @ (matrix @ right)) / float(left @ right)
        if abs(estimate - previous) <= INVERSE_TOL * estimate:
            break
    right, left = vectors["right"], vectors["left"]
    bound = min(c, float(np.max((matrix @ right) / right)))
    if starts is not None:
        starts["right"], starts["left"] = right.copy(), left.copy()
    return Perron(bound, min(estimate, bound), left, right)


def _shifted_solver(ordering: TurnGraphOrdering, rewards: NDArray[np.float64], c: float) -> PartitionSolver | None:
    """The factorisation of I − exp(r)/c, or None when it meets a non-positive pivot (exactly when ρ ≥ c)."""
    try:
        return PartitionSolver(ordering, rewards - math.log(c))
    except DivergentRewardError:
        return None


def within(ordering: TurnGraphOrdering, rewards: NDArray[np.float64], c: float) -> bool:
    """Exactly whether ρ(exp(r)) < c for rewards r (k,): I − exp(r)/c factorises with positive pivots."""
    return _shifted_solver(ordering, rewards, c) is not None


def certify_shift(
    network: RoadNetwork,
    rewards: NDArray[np.float64],
    margin: float = MARGIN,
    *,
    ordering: TurnGraphOrdering | None = None,
    starts: PerronStarts | None = None,
) -> float:
    """The reward shift c ≤ 0 to add to every turn so that the certified bound on ρ(exp(r + c)) = e^c ρ(exp(r))
    is at most ``margin``: 0 when it already is (the usual case: with the ``ordering``, one factorisation says
    so), else −log(bound / margin) − 1e-9."""
    if ordering is not None and within(ordering, rewards, margin):
        return 0.0
    bound = spectral_radius_bound(network, rewards, ordering=ordering, starts=starts)
    return 0.0 if bound <= margin else -math.log(bound / margin) - 1e-9


def spectral_radius_bound(
    network: RoadNetwork,
    rewards: NDArray[np.float64],
    *,
    ordering: TurnGraphOrdering | None = None,
    starts: PerronStarts | None = None,
) -> float:
    """A certified upper bound on ρ(exp(r)): what each weights row stores as its margin. With the network's
    solver ``ordering``, ρ̂ (1 + TIGHT) certified by factorisation when it can be; otherwise (or failing that)
    the Collatz–Wielandt bound, refined patiently near ``MARGIN`` so a bound just above it is not merely loose.
    ``starts``: Perron vectors to begin the power iteration from (a fit's)."""
    if rewards.size == 0:
        return 0.0
    if ordering is not None:
        for c in (MARGIN, 1.0):
            found = inverse_perron(ordering, network, rewards, c, starts=None if starts is None else dict(starts))
            if found is not None:
                tight = found.estimate * (1.0 + TIGHT)
                if found.bound <= tight:  # Collatz–Wielandt at converged vectors is tight already
                    return float(found.bound)
                return float(tight) if 0.0 < tight and within(ordering, rewards, tight) else found.bound
    matrix = turn_matrix(network, rewards)
    return _warm_power(matrix, "right", MAX_ITERATIONS, None if starts is None else dict(starts), refine=True)[0]


def _perron_flow(found: Perron, network: RoadNetwork, rewards: NDArray[np.float64]) -> NDArray[np.float64]:
    """(k,) u_s A_{s,t} v_t / (uᵀ A v) per turn: ∂ log ρ / ∂ r_{s→t} (the Perron sensitivity; sums to 1)."""
    flow = found.left[network.turn_sources] * np.exp(rewards) * found.right[network.turn_targets]
    return np.asarray(flow / flow.sum(), dtype=np.float64)


def log_rho_gradient(
    network: RoadNetwork, features: NDArray[np.float64], rewards: NDArray[np.float64], found: Perron
) -> NDArray[np.float64]:
    """(d,) ∇_θ log ρ(A) = Σ_turns u_s A_{s,t} v_t f_{s→t} / (uᵀ A v) at rewards r = F θ (F: (k, d)), from the
    Perron vectors of ``perron``."""
    return np.asarray(_perron_flow(found, network, rewards) @ features, dtype=np.float64)


class Barrier(NamedTuple):
    """The margin barrier at one θ: value, gradient (d,), a positive semi-definite curvature (d, d) for a
    maximiser, the certified bound on ρ, ∇ log ρ (d,), the slack log margin − log ρ̂ and the Perron state."""

    value: float
    gradient: NDArray[np.float64]
    curvature: NDArray[np.float64]
    bound: float
    log_rho_gradient: NDArray[np.float64]
    slack: float
    found: Perron


def _barrier_point(
    ordering: TurnGraphOrdering,
    network: RoadNetwork,
    rewards: NDArray[np.float64],
    margin: float,
    starts: PerronStarts | None,
) -> tuple[Perron, float] | None:
    """The Perron state (``inverse_perron`` at c = ``margin``, from copies of ``starts``) and the slack
    log margin − log ρ̂ of both barriers; None unless ρ < ``margin``, exactly."""
    found = inverse_perron(ordering, network, rewards, margin, starts=None if starts is None else dict(starts))
    if found is None:
        return None
    return found, math.log(margin) - math.log(max(found.estimate, 1e-300))


def margin_barrier(
    ordering: TurnGraphOrdering,
    network: RoadNetwork,
    features: NDArray[np.float64],
    rewards: NDArray[np.float64],
    *,
    mu: float = BARRIER,
    margin: float = MARGIN,
    starts: PerronStarts | None = None,
) -> Barrier | None:
    """The barrier B(θ) = μ log(log margin − log ρ(θ)) at rewards r = F θ (``features`` F: (k, d)), with the
    Gauss–Newton part of −∇²B, μ ∇ℓ ∇ℓᵀ / (c − ℓ)² (ℓ = log ρ), as its curvature; None when ρ ≥ ``margin``
    (feasibility is exact: a factorisation). ``starts``: Perron vectors to begin from (not changed: a fit
    adopts ``Barrier.found``'s vectors when it accepts a step, so that every trial of one line search starts
    from the same vectors and the barrier is one smooth function along it)."""
    point = _barrier_point(ordering, network, rewards, margin, starts)
    if point is None:
        return None
    found, slack = point
    gradient_log_rho = log_rho_gradient(network, features, rewards, found)
    gradient = -mu / slack * gradient_log_rho
    curvature = mu / slack**2 * np.outer(gradient_log_rho, gradient_log_rho)
    return Barrier(float(mu * math.log(slack)), gradient, curvature, found.bound, gradient_log_rho, slack, found)


def segment_margin_barrier(
    ordering: TurnGraphOrdering,
    network: RoadNetwork,
    rewards: NDArray[np.float64],
    *,
    mu: float = BARRIER,
    margin: float = MARGIN,
    starts: PerronStarts | None = None,
) -> tuple[float, NDArray[np.float64], float] | None:
    """The same barrier as a function of per-segment residuals δ (a reward added to every turn into a
    segment): its value, gradient (m,) — ∂ log ρ / ∂δ_t = Σ_{turns into t} u_s A_{s,t} v_t / (uᵀ A v) — and the
    certified bound; None when ρ ≥ ``margin``. ``starts`` is updated with the Perron vectors found."""
    point = _barrier_point(ordering, network, rewards, margin, starts)
    if point is None:
        return None
    found, slack = point
    if starts is not None:
        starts["right"], starts["left"] = found.right, found.left
    flow = _perron_flow(found, network, rewards)
    gradient_log_rho = np.bincount(network.turn_targets, weights=flow, minlength=network.n_segments).astype(np.float64)
    return float(mu * math.log(slack)), -mu / slack * gradient_log_rho, found.bound
