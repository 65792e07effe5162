"""Synthetic cities the model tests share."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from models.maxent.graph import TurnGraph
from models.network.features import turn_features
from models.network.synthetic import synthetic_city

#: a plausible driver: time counts, left turns a little, U-turns a lot
TYPICAL = {"constant": -1.0, "time_min": -1.2, "turn_left": -0.6, "turn_u": -3.0}


def city_with_driver(seed: int, segments: int = 900) -> tuple[TurnGraph, NDArray[np.float64]]:
    """A synthetic city of about ``segments`` segments and the typical driver's θ on it."""
    network, _ = synthetic_city(segments, np.random.default_rng(seed))
    graph = TurnGraph(network, turn_features(network))
    return graph, graph.theta_from(TYPICAL)
