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
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models.network import RoadNetwork

#: Every weights row training writes has a certified ρ(A) ≤ MARGIN.
MARGIN = 0.95
#: Strength of the barrier, in units of the per-trip mean log-likelihood.
BARRIER = 1e-3
#: Power iterations allowed per estimate, and the relative change of the bound that ends them early.
MAX_ITERATIONS = 1000
BOUND_TOL = 1e-7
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


def _power(matrix: sp.csr_matrix, iterations: int) -> tuple[float, float, NDArray[np.float64]]:
    """(Collatz–Wielandt upper bound, estimate, v) from power iterations on (A + I) / 2 (same Perron vector,
    no trouble with periodic graphs), started at v = 1 (whose bound is the largest row sum)."""
    v = np.ones(matrix.shape[0])
    best = math.inf
    estimate = math.nan
    since = 0
    for _ in range(max(iterations, 1)):
        product = matrix @ v
        ratio = product / v
        bound = float(ratio.max())
        estimate = float(product @ v / (v @ v))
        if bound < best * (1.0 - BOUND_TOL):
            best, since = bound, 0
        else:
            best = min(best, bound)
            since += 1
            if since >= 20:
                break
        v = 0.5 * (product + v)
        v = np.maximum(v / v.max(), FLOOR)
    return best, min(estimate, best), v


def perron(network: RoadNetwork, rewards: NDArray[np.float64], *, iterations: int = MAX_ITERATIONS) -> Perron:
    """The certified bound, an estimate and both Perron vectors of A = exp(r) for rewards r (k,)."""
    if rewards.size == 0:
        ones = np.ones(network.n_segments)
        return Perron(0.0, 0.0, ones, ones)
    matrix = turn_matrix(network, rewards)
    bound, estimate, right = _power(matrix, iterations)
    _, _, left = _power(matrix.T.tocsr(), iterations)
    return Perron(bound, estimate, left, right)


def spectral_radius_bound(network: RoadNetwork, rewards: NDArray[np.float64]) -> float:
    """A certified upper bound on ρ(exp(r)): what each weights row stores as its margin."""
    if rewards.size == 0:
        return 0.0
    return _power(turn_matrix(network, rewards), MAX_ITERATIONS)[0]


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
