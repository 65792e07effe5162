"""Evaluation metrics on segment paths."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def route_match(length_m: NDArray[np.float64], true_path: NDArray[np.int64], predicted: NDArray[np.int64]) -> float:
    """Share of the true path's length that the predicted path covers (seed Table 2, "Matching")."""
    true_unique = np.unique(true_path)
    total = float(length_m[true_unique].sum())
    if total <= 0.0:
        return 1.0
    covered = np.intersect1d(true_unique, np.unique(predicted), assume_unique=True)
    return float(length_m[covered].sum()) / total
