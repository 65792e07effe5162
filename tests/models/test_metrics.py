import numpy as np
import pytest

from models.evaluation.metrics import (
    decision_steps,
    destination_errors_km,
    mean_log_probability,
    prefix_end,
    route_match,
    share_at_least,
    turn_accuracy,
)


def test_route_match_is_the_covered_share_of_true_length():
    length = np.array([100.0, 200.0, 300.0, 400.0])
    assert route_match(length, np.array([0, 1, 2]), np.array([0, 1, 2])) == 1.0
    assert route_match(length, np.array([0, 1, 2]), np.array([0, 3, 2])) == pytest.approx(400.0 / 600.0)
    assert route_match(length, np.array([0, 1]), np.array([3])) == 0.0
    # Revisits do not count twice.
    assert route_match(length, np.array([0, 1, 0]), np.array([1, 1])) == pytest.approx(200.0 / 300.0)


def test_share_at_least_counts_trips_at_or_over_the_threshold():
    assert share_at_least(np.array([1.0, 0.9, 0.89, 0.2])) == 0.5
    assert share_at_least(np.array([0.3]), 0.3) == 1.0
    assert np.isnan(share_at_least(np.array([])))


def test_mean_log_probability_is_nan_without_probabilities_and_minus_inf_for_a_ruled_out_path():
    assert mean_log_probability(np.array([-2.0, -4.0])) == -3.0
    assert np.isnan(mean_log_probability(np.array([-1.0, np.nan])))
    assert mean_log_probability(np.array([-1.0, -np.inf])) == -np.inf


def test_prefix_end_finds_the_segment_reached_after_a_share_of_the_length():
    length = np.array([100.0, 300.0, 100.0, 500.0])
    path = np.array([0, 1, 2, 3])  # ends at 100, 400, 500, 1000 m
    assert prefix_end(length, path, 0.0) == 0
    assert prefix_end(length, path, 0.1) == 0  # 100 m: the end of the first segment
    assert prefix_end(length, path, 0.11) == 1
    assert prefix_end(length, path, 0.4) == 1
    assert prefix_end(length, path, 0.45) == 2
    assert prefix_end(length, path, 0.9) == 3
    assert prefix_end(length, path, 1.0) == 3
    with pytest.raises(ValueError, match="fraction"):
        prefix_end(length, path, 1.5)


def test_destination_errors_are_the_top_distance_and_the_expected_distance_in_km():
    xy = np.array([[0.0, 0.0], [3000.0, 4000.0], [0.0, 1000.0]])
    probability = np.array([0.5, 0.25, 0.25])
    top, expected = destination_errors_km(xy, probability, np.array([0.0, 0.0]), np.array([0.0, 0.0]))
    assert top == 0.0
    assert expected == pytest.approx(0.25 * 5.0 + 0.25 * 1.0)
    top, _ = destination_errors_km(xy, probability, np.array([3000.0, 4000.0]), np.array([0.0, 0.0]))
    assert top == pytest.approx(5.0)


def test_decisions_are_the_steps_with_a_choice_and_turn_accuracy_counts_hits():
    # Segment 0 has 2 turns out, 1 has 1, 2 has 3, 3 has none.
    offsets = np.array([0, 2, 3, 6, 6])
    np.testing.assert_array_equal(decision_steps(offsets, np.array([0, 1, 2, 3])), [0, 2])
    np.testing.assert_array_equal(decision_steps(offsets, np.array([1])), [])
    assert turn_accuracy(np.array([4, 5, 6]), np.array([4, 0, 6])) == pytest.approx(2 / 3)
    assert np.isnan(turn_accuracy(np.array([]), np.array([])))
    with pytest.raises(ValueError):
        turn_accuracy(np.array([1]), np.array([1, 2]))
