"""How far the trip has come (``models.maxent.progress``): the hazard against counting, and the mixture."""

import numpy as np
import pytest

from models.maxent.progress import TripProgress, toward_car


def test_the_chance_of_ending_soon_counts_the_trips_that_ended_within_the_stretch():
    lengths = np.array([1000.0, 1200.0, 1400.0, 3000.0, 5000.0, 5100.0, 9000.0])
    progress = TripProgress(lengths, stretch_m=500.0)
    for driven in (0.0, 900.0, 1100.0, 2900.0, 4800.0, 8000.0, 9500.0):
        longer = (lengths > driven).sum()
        ending = ((lengths > driven) & (lengths <= driven + 500.0)).sum()
        # add-one smoothed survival S(d) = (longer + 1) / (n + 1)
        expected = ending / (longer + 1.0)
        assert progress.ending_soon(driven) == pytest.approx(expected)
    assert 0.0 <= progress.ending_soon(1e9) < 1.0
    with pytest.raises(ValueError):
        TripProgress(lengths, stretch_m=0.0)


def test_the_mixture_keeps_a_distribution_and_puts_q_at_the_car():
    posterior = np.random.default_rng(3).dirichlet(np.ones(20))
    mixed = toward_car(posterior, 7, 0.3)
    assert mixed.sum() == pytest.approx(1.0)
    assert mixed[7] == pytest.approx(0.7 * posterior[7] + 0.3)
    np.testing.assert_allclose(np.delete(mixed, 7), 0.7 * np.delete(posterior, 7))
    np.testing.assert_array_equal(toward_car(posterior, 7, 0.0), posterior)
