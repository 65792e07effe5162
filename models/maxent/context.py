"""Weights by context: one θ per departure time band (or any label a trip carries), shrunk toward the
population's (seed section 5.1: the same driver weighs time and turns differently at rush hour and at night).

Each context's θ ~ N(θ_pop, I/s) is ``steps`` Newton steps from the population's on that context's trips (the
first with the population's Fisher information, as the groups of ``fit_hierarchical``; None: to convergence); the
strength s is the one in ``strengths`` with the best held-out likelihood on a share of each context's trips
(``choose_strength``)."""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.maxent.graph import TurnGraph
from models.maxent.hierarchy import FitMany, choose_strength, fit_members, pooled_fisher, serial_fits
from models.maxent.learning import TripData

#: strengths (in trips) a context's θ is shrunk toward the population's with: wide, so the choice is interior
STRENGTHS = (4.0, 16.0, 64.0, 256.0, 1024.0)


@dataclass(frozen=True)
class ContextWeights:
    """θ (d,) per context label, the chosen strength and every strength's held-out mean log-likelihood."""

    theta: dict[Hashable, NDArray[np.float64]]
    strength: float
    held_out: dict[float, float]

    def for_label(self, label: Hashable, population: NDArray[np.float64]) -> NDArray[np.float64]:
        """The context's θ, or ``population`` for a context without training trips."""
        return self.theta.get(label, population)


def fit_context_weights(
    graph: TurnGraph,
    trips: TripData,
    labels: Sequence[Hashable],
    population: NDArray[np.float64],
    *,
    rng: np.random.Generator,
    strengths: Sequence[float] = STRENGTHS,
    holdout: float = 0.25,
    max_iter: int = 100,
    steps: int | None = 2,
    fit_many: FitMany | None = None,
) -> ContextWeights:
    """One θ per distinct label of ``labels`` (n,), one per trip of ``trips``, on ``graph`` (with the
    population's residuals, if any), shrunk toward ``population`` (d,)."""
    labels_arr = np.asarray(labels, dtype=object)
    if labels_arr.shape != (trips.n_trips,):
        raise ValueError("labels need one entry per trip")
    fits = fit_many or serial_fits(graph)
    members = {label: np.nonzero(labels_arr == label)[0] for label in dict.fromkeys(labels_arr.tolist())}
    priors = {label: np.asarray(population, dtype=np.float64) for label in members}
    fisher = pooled_fisher(graph, trips, population) if steps is not None else None
    fishers = {label: fisher for label in members}
    strength, scores = choose_strength(
        graph, fits, trips, members, priors, strengths, holdout, rng, max_iter, None, steps, fishers
    )
    theta = fit_members(fits, trips, members, priors, strength, max_iter, steps, fishers)
    return ContextWeights(theta, strength, scores)
