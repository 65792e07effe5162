import numpy as np
import pytest

from models.metrics import route_match


def test_route_match_is_the_covered_share_of_true_length():
    length = np.array([100.0, 200.0, 300.0, 400.0])
    assert route_match(length, np.array([0, 1, 2]), np.array([0, 1, 2])) == 1.0
    assert route_match(length, np.array([0, 1, 2]), np.array([0, 3, 2])) == pytest.approx(400.0 / 600.0)
    assert route_match(length, np.array([0, 1]), np.array([3])) == 0.0
    # Revisits do not count twice.
    assert route_match(length, np.array([0, 1, 0]), np.array([1, 1])) == pytest.approx(200.0 / 300.0)
