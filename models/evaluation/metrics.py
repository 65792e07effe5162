"""Evaluation metrics on segment paths and destination predictions (seed Tables 2–3 and Fig. 4).

Paths are (n,) segment ids; ``length_m`` is the network's (m,) segment lengths; positions are (m, 2) local
metres (``models.maxent.destinations.SegmentIndex.xy``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

# the fractions a trip is seen at and where it is then: shared with the served best guess
from models.maxent.progress import TRIP_FRACTIONS as TRIP_FRACTIONS
from models.maxent.progress import prefix_end as prefix_end


def route_match(length_m: NDArray[np.float64], true_path: NDArray[np.int64], predicted: NDArray[np.int64]) -> float:
    """Share of the true path's length that the predicted path covers (seed Table 2, "Matching")."""
    true_unique = np.unique(true_path)
    total = float(length_m[true_unique].sum())
    if total <= 0.0:
        return 1.0
    covered = np.intersect1d(true_unique, np.unique(predicted), assume_unique=True)
    return float(length_m[covered].sum()) / total


def share_at_least(values: NDArray[np.float64], threshold: float = 0.9) -> float:
    """Share of trips whose value (e.g. route match) is at least ``threshold`` (seed "90% Match");
    NaN for no trips."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return float("nan")
    # A match computed as a ratio of float sums may land a hair under an exact threshold.
    return float(np.mean(values >= threshold - 1e-12))


def mean_log_probability(log_probabilities: NDArray[np.float64]) -> float:
    """Mean log-probability of the true paths; NaN when the model gives none (not probabilistic).
    A path the model rules out (−inf) makes the mean −inf, as it should."""
    values = np.asarray(log_probabilities, dtype=np.float64)
    if values.size == 0 or np.isnan(values).any():
        return float("nan")
    return float(values.mean())


def destination_errors_km(
    xy: NDArray[np.float64],
    probability: NDArray[np.float64],
    top_xy: NDArray[np.float64],
    true_xy: NDArray[np.float64],
) -> tuple[float, float]:
    """(top-1 error, probability-weighted error) in km: the distance from the predicted location ``top_xy``
    (2,) to the true end ``true_xy`` (2,), and Σ_s P(s) · |xy_s − true| over the (m,) distribution."""
    top = float(np.hypot(*(np.asarray(top_xy) - true_xy))) / 1000.0
    distance = np.hypot(xy[:, 0] - true_xy[0], xy[:, 1] - true_xy[1])
    total = float(probability.sum())
    expected = float(probability @ distance) / total / 1000.0 if total > 0 else float("nan")
    return top, expected


def decision_steps(turn_offsets: NDArray[np.int64], path: NDArray[np.int64]) -> NDArray[np.int64]:
    """(j,) the steps i of a path at which the driver had a choice: path[i] has ≥ 2 turns out and the trip
    goes on (turn prediction is scored only there)."""
    at = np.asarray(path[:-1], dtype=np.int64)
    choices = turn_offsets[at + 1] - turn_offsets[at]
    return np.nonzero(choices >= 2)[0].astype(np.int64)


def turn_accuracy(predicted_next: NDArray[np.int64], true_next: NDArray[np.int64]) -> float:
    """Share of decisions where the predicted next segment is the one taken; NaN for none."""
    predicted_next, true_next = np.asarray(predicted_next), np.asarray(true_next)
    if predicted_next.shape != true_next.shape:
        raise ValueError("one prediction per decision")
    return float(np.mean(predicted_next == true_next)) if true_next.size else float("nan")


def adjusted_rand_index(truth: NDArray[np.integer], found: NDArray[np.integer]) -> float:
    """Hubert and Arabie's adjusted Rand index of two labellings (n,) of the same items: 1 for the same
    partition (whatever the label names), about 0 for independent ones."""
    truth, found = np.asarray(truth), np.asarray(found)
    if truth.shape != found.shape or truth.ndim != 1:
        raise ValueError("two labellings of the same items are needed")
    _, a = np.unique(truth, return_inverse=True)
    _, b = np.unique(found, return_inverse=True)
    table = np.zeros((a.max() + 1, b.max() + 1))
    np.add.at(table, (a, b), 1.0)

    def pairs(x: NDArray[np.float64]) -> float:
        return float((x * (x - 1.0) / 2.0).sum())

    both, rows, columns = pairs(table), pairs(table.sum(axis=1)), pairs(table.sum(axis=0))
    expected = rows * columns / pairs(np.array([float(truth.shape[0])]))
    top = 0.5 * (rows + columns)
    return 1.0 if top == expected else (both - expected) / (top - expected)
