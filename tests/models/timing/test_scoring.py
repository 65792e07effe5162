"""models.timing.scoring: cutting a timed trip, remaining times by goal, calibration of the interval."""

import numpy as np
import pytest

from models.network.features import travel_time_s
from models.network.planning import RoutePlanner
from models.network.synthetic import synthetic_city
from models.timing.scoring import Calibration, CasePrediction, cut_trip, driven_moments, remaining_by_goal


def test_cutting_a_trip_at_half_its_time():
    length = np.full(6, 100.0)
    path = np.arange(6)
    times = np.array([0.0, 10.0, 20.0, 30.0, 40.0])
    positions = np.array([50.0, 150.0, 250.0, 350.0, 450.0])  # 10 m/s from the middle of segment 0
    case = cut_trip(path, length, times, positions, 0.5)
    assert case is not None
    assert case.prefix.tolist() == [0, 1, 2] and case.current == 2
    assert (case.first_done, case.current_done) == (0.5, 0.5)
    assert (case.elapsed_s, case.total_s, case.done_m, case.at_s) == (20.0, 40.0, 200.0, 20.0)
    mean = np.full(6, 10.0)
    assert driven_moments(case, mean, np.ones(6)) == (20.0, 2.0)  # half of 0, all of 1, half of 2
    assert cut_trip(path, length, times, positions, 0.01) is None  # still on the first segment


def test_remaining_by_goal_follows_the_cheapest_route():
    network, _ = synthetic_city(1500, np.random.default_rng(5))
    seconds = travel_time_s(network)
    planner = RoutePlanner(network, seconds[network.turn_targets])
    rng = np.random.default_rng(6)
    start = int(rng.integers(network.n_segments))
    case = cut_trip(
        np.array([start, int(network.successors(start)[0])]),
        network.length_m,
        np.array([0.0, 5.0, 10.0]),
        np.array([0.0, network.length_m[start], network.length_m[start] + 1.0]),
        1.0,
    )
    assert case is not None
    columns = np.column_stack([seconds, np.ones(network.n_segments), network.length_m])
    out = remaining_by_goal(planner, case, columns)
    for goal in rng.choice(network.n_segments, 20, replace=False):
        route = planner.route(case.current, int(goal)).segments
        expected = columns[route].sum(axis=0) - case.current_done * columns[case.current] - 0.5 * columns[goal]
        np.testing.assert_allclose(out[goal], np.maximum(expected, [1.0, 0.0, 1.0]), rtol=1e-9)


def _prediction(mu, sigma):
    one = np.array([1.0])
    return CasePrediction(0.0, one, mu * one, sigma * one, mu * one, mu * one, 0.0, 0.0, 0.0)


def test_calibration_shifts_and_widens_to_cover():
    """A model whose log remaining times are 0.3 too short and whose spread is half the truth's: calibrated on
    one set of cases, its interval covers ~80 % of new ones (uncalibrated: far less)."""
    rng = np.random.default_rng(7)

    def cases(n):
        mu = rng.uniform(4.0, 7.0, n)
        truth = np.exp(mu + 0.3 + rng.normal(0.0, 0.4, n))
        return [_prediction(m, 0.2) for m in mu], truth

    seen, seen_truth = cases(2000)
    calibration = Calibration.fit(seen, seen_truth)
    assert calibration.shift == pytest.approx(0.3, abs=0.03)
    new, truth = cases(2000)
    covered = np.mean([lo <= t <= hi for p, t in zip(new, truth, strict=True) for lo, hi in [calibration.interval(p)]])
    raw = np.mean([lo <= t <= hi for p, t in zip(new, truth, strict=True) for lo, hi in [Calibration().interval(p)]])
    assert 0.77 <= covered <= 0.83 and raw < 0.5
