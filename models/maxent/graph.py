"""The turn graph a model reasons over: a road network, its turn features, and the solver ordering."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from models import kernels
from models.maxent.partition import PartitionSolver, TurnGraphOrdering
from models.network.features import TurnFeatures
from models.network.roads import RoadNetwork


@dataclass(frozen=True, eq=False)
class TurnGraph:
    """A network with its (k, d) turn features. Rewards are θ·f per turn, plus ``segment_rewards[t]`` (m,)
    for every turn that enters segment t when the graph carries learned per-segment residuals (the
    population's, ``models.maxent.residuals``); ``solver(θ)`` factorises once."""

    network: RoadNetwork
    features: TurnFeatures
    segment_rewards: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if self.features.values.shape[0] != self.network.n_turns:
            raise ValueError("features must have one row per turn of the network")
        if self.segment_rewards is not None:
            if self.segment_rewards.shape != (self.network.n_segments,) or not np.all(
                np.isfinite(self.segment_rewards)
            ):
                raise ValueError(f"segment_rewards must be {self.network.n_segments} finite numbers")
            self.segment_rewards.setflags(write=False)

    def with_segment_rewards(self, segment_rewards: NDArray[np.float64] | None) -> TurnGraph:
        """The same network and features with other per-segment residuals (None: none); the solver ordering
        (computed here if it was not yet: it depends only on the network) is shared, not recomputed."""
        self.ordering  # noqa: B018
        other = TurnGraph(
            self.network,
            self.features,
            None if segment_rewards is None else np.array(segment_rewards, dtype=np.float64),
        )
        for name in ("ordering", "sparse_features"):
            if name in self.__dict__:
                other.__dict__[name] = self.__dict__[name]
        return other

    @property
    def feature_names(self) -> tuple[str, ...]:
        return self.features.names

    @property
    def n_features(self) -> int:
        return len(self.features.names)

    @cached_property
    def ordering(self) -> TurnGraphOrdering:
        """The fill-reducing ordering, computed once per network."""
        return TurnGraphOrdering.for_turns(self.network.turn_offsets, self.network.turn_targets)

    @cached_property
    def sparse_features(self) -> kernels.Sparse:
        """The (k, d) feature matrix by rows (CSR): most turns have few non-zeros."""
        return kernels.compressed(sp.csr_matrix(self.features.values))

    def rewards(self, theta: NDArray[np.float64]) -> NDArray[np.float64]:
        """(k,) θ·f for every turn (plus the entered segment's residual when the graph carries them)."""
        theta = np.ascontiguousarray(theta, dtype=np.float64)
        if theta.shape != (self.n_features,):
            raise ValueError(f"theta must have shape ({self.n_features},), got {theta.shape}")
        rewards = np.empty(self.network.n_turns)
        segment_rewards = self.segment_rewards if self.segment_rewards is not None else np.zeros(0)
        kernels.turn_rewards(self.sparse_features, theta, self.network.turn_targets, segment_rewards, rewards)
        return rewards

    def solver(self, theta: NDArray[np.float64]) -> PartitionSolver:
        """Partition functions for weights θ (raises ``DivergentRewardError`` if Z is infinite)."""
        return PartitionSolver(self.ordering, self.rewards(theta))

    def theta_from(self, weights: dict[str, float]) -> NDArray[np.float64]:
        """(d,) a weight vector from feature names (others 0); an unknown name is an error."""
        theta = np.zeros(self.n_features)
        for name, value in weights.items():
            if name not in self.feature_names:
                raise ValueError(f"unknown feature {name!r}")
            theta[self.feature_names.index(name)] = value
        return theta
