"""The convergence margin of the MaxEnt path model: how far A = exp(θ·f) on the turns is from divergence.

Z = (I − A)⁻¹ = Σ_n Aⁿ is finite exactly when the spectral radius ρ(A) < 1, and it is well-posed — paths do not
wander — only with a margin. Every θ the fit accepts has a *certified* ρ(A) ≤ ``MARGIN``: the Collatz–Wielandt
bound ρ(A) ≤ max_s (A v)_s / v_s, which holds for every v > 0, evaluated at the Perron vector estimate v of a
power iteration (``perron``). The fit treats any θ whose bound exceeds the margin as infeasible and adds the log
barrier μ log(log MARGIN − log ρ(θ)) (``margin_barrier``). log ρ(exp(θ·f)) is a convex function of θ (Kingman
1961: the spectral radius of a matrix of log-convex entries is log-convex), so the admissible set is convex and
the penalised likelihood stays a concave problem on it. Its gradient is the Perron sensitivity
∇ log ρ = Σ_turns u_s A_{s,t} v_t f_{s→t} / (uᵀ A v), with u and v the left and right Perron vectors.

A plain row-sum bound (‖A‖_∞ ≤ MARGIN) would be simpler, but on Porto it forces a per-decision cost that halves
the spectral radius (0.42) and costs most of the likelihood: ρ is set by a few cheap local cycles, not by the
busiest junction.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models import kernels
from models.network import RoadNetwork

#: Every weights row training writes has a certified ρ(A) ≤ MARGIN.
MARGIN = 0.95
#: Strength of the barrier, in units of the per-trip mean log-likelihood.
BARRIER = 1e-3
#: Power iterations allowed per estimate, and the relative change of the bound that ends them early.
MAX_ITERATIONS = 1000
BOUND_TOL = 1e-6
PATIENCE = 10
#: Perron vector entries are floored at this share of the largest, so v > 0 and the bound is valid.
FLOOR = 1e-300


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


#: The last Perron vector estimate per (network, side): consecutive θ of a fit are close, so starting there
#: takes a few iterations instead of hundreds. Any v > 0 gives a valid bound, so a stale or racing start is
#: only slower, never wrong.
_STARTS: weakref.WeakKeyDictionary[RoadNetwork, dict[str, NDArray[np.float64]]] = weakref.WeakKeyDictionary()


def _power(
    matrix: sp.csr_matrix, iterations: int, start: NDArray[np.float64] | None = None
) -> tuple[float, float, NDArray[np.float64]]:
    """(Collatz–Wielandt upper bound, estimate, v) from power iterations on (A + I) / 2 (same Perron vector,
    no trouble with periodic graphs) from ``start`` (default v = 1, whose bound is the largest row sum);
    compiled."""
    n = matrix.shape[0]
    v = np.ones(n) if start is None or start.shape != (n,) else np.maximum(start, FLOOR)
    bound, estimate = kernels.power_bound(
        matrix.indptr.astype(np.int64),
        matrix.indices.astype(np.int32),
        matrix.data.astype(np.float64),
        v,
        max(iterations, 1),
        BOUND_TOL,
        PATIENCE,
        FLOOR,
    )
    return float(bound), float(estimate), v


def _warm_power(
    network: RoadNetwork, matrix: sp.csr_matrix, side: str, iterations: int
) -> tuple[float, float, NDArray]:
    starts = _STARTS.setdefault(network, {})
    bound, estimate, v = _power(matrix, iterations, starts.get(side))
    starts[side] = v.copy()
    return bound, estimate, v


def perron(network: RoadNetwork, rewards: NDArray[np.float64], *, iterations: int = MAX_ITERATIONS) -> Perron:
    """The certified bound, an estimate and both Perron vectors of A = exp(r) for rewards r (k,)."""
    if rewards.size == 0:
        ones = np.ones(network.n_segments)
        return Perron(0.0, 0.0, ones, ones)
    matrix = turn_matrix(network, rewards)
    bound, estimate, right = _warm_power(network, matrix, "right", iterations)
    _, _, left = _warm_power(network, matrix.T.tocsr(), "left", iterations)
    return Perron(bound, estimate, left, right)


def spectral_radius_bound(network: RoadNetwork, rewards: NDArray[np.float64]) -> float:
    """A certified upper bound on ρ(exp(r)): what each weights row stores as its margin."""
    if rewards.size == 0:
        return 0.0
    return _warm_power(network, turn_matrix(network, rewards), "right", MAX_ITERATIONS)[0]


def log_rho_gradient(
    network: RoadNetwork, features: NDArray[np.float64], rewards: NDArray[np.float64], found: Perron
) -> NDArray[np.float64]:
    """(d,) ∇_θ log ρ(A) = Σ_turns u_s A_{s,t} v_t f_{s→t} / (uᵀ A v) at rewards r = F θ (F: (k, d)), from the
    Perron vectors of ``perron``."""
    flow = found.left[network.turn_sources] * np.exp(rewards) * found.right[network.turn_targets]
    return np.asarray((flow @ features) / flow.sum(), dtype=np.float64)


def margin_barrier(
    network: RoadNetwork,
    features: NDArray[np.float64],
    rewards: NDArray[np.float64],
    *,
    mu: float = BARRIER,
    margin: float = MARGIN,
) -> tuple[float, NDArray[np.float64], NDArray[np.float64], float] | None:
    """The barrier B(θ) = μ log(log margin − log ρ(θ)) at rewards r = F θ (``features`` F: (k, d)): its value,
    gradient (d,), a positive semi-definite curvature (d, d) for a maximiser (the Gauss–Newton part of −∇²B,
    μ ∇ℓ ∇ℓᵀ / (c − ℓ)², ℓ = log ρ) and the certified bound on ρ; None when the bound is not below ``margin``."""
    found = perron(network, rewards)
    if not found.bound < margin:
        return None
    slack = math.log(margin) - math.log(max(found.estimate, 1e-300))
    gradient_log_rho = log_rho_gradient(network, features, rewards, found)
    gradient = -mu / slack * gradient_log_rho
    curvature = mu / slack**2 * np.outer(gradient_log_rho, gradient_log_rho)
    return float(mu * math.log(slack)), gradient, curvature, found.bound


def segment_margin_barrier(
    network: RoadNetwork, rewards: NDArray[np.float64], *, mu: float = BARRIER, margin: float = MARGIN
) -> tuple[float, NDArray[np.float64], float] | None:
    """The same barrier as a function of per-segment residuals δ (a reward added to every turn into a
    segment): its value, gradient (m,) — ∂ log ρ / ∂δ_t = Σ_{turns into t} u_s A_{s,t} v_t / (uᵀ A v) — and the
    certified bound; None when the bound is not below ``margin``."""
    found = perron(network, rewards)
    if not found.bound < margin:
        return None
    slack = math.log(margin) - math.log(max(found.estimate, 1e-300))
    flow = found.left[network.turn_sources] * np.exp(rewards) * found.right[network.turn_targets]
    gradient_log_rho = np.bincount(network.turn_targets, weights=flow, minlength=network.n_segments) / flow.sum()
    return float(mu * math.log(slack)), -mu / slack * gradient_log_rho, found.bound
