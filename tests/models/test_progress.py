"""How far the trip has come (``models.maxent.progress``): the hazard against counting, q(d) against the
frequencies it is fitted to, the pull toward the car, and the choice of stretch on held-out guesses."""

import dataclasses
import itertools

import numpy as np
import pytest

from models.maxent.progress import (
    DRIVEN_GRID_M,
    TRIP_FRACTIONS,
    EndingSoon,
    GuessCases,
    TripProgress,
    choose_ending,
    prefixes,
    pulled_guess,
)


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


def _trips(n: int, seed: int = 0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Paths over 100 m segments whose lengths are log-normal (a median of 3 km), as taxi trips are."""
    rng = np.random.default_rng(seed)
    length_m = np.full(2000, 100.0)
    counts = np.clip(np.round(np.exp(rng.normal(np.log(30), 0.6, n))), 3, 1999).astype(int)
    return length_m, [np.arange(k, dtype=np.int64) for k in counts]


def test_prefixes_are_the_scored_fractions_of_each_trip_with_the_current_segment_driven():
    length_m = np.array([100.0, 300.0, 600.0])
    driven, remaining = prefixes(length_m, [np.array([0, 1, 2])], (0.1, 0.4, 0.5))
    np.testing.assert_array_equal(driven, [100.0, 400.0, 1000.0])  # 50 %: on the segment that reaches it
    np.testing.assert_array_equal(remaining, [900.0, 600.0, 0.0])


def test_q_matches_the_share_of_prefixes_that_end_within_the_stretch_at_each_driven_length():
    length_m, paths = _trips(4000)
    ending = EndingSoon.fit(length_m, paths, 1000.0)
    driven, remaining = prefixes(length_m, paths)
    q = ending.probability(driven)
    assert np.all((q >= 0) & (q <= 1))
    # Within bins of driven length holding many prefixes, q is the observed frequency (a logistic fit on
    # two smooth features of d: a few points of slack).
    edges = np.quantile(driven, np.linspace(0, 1, 9))
    for low, high in itertools.pairwise(edges):
        at = (driven >= low) & (driven < high)
        assert q[at].mean() == pytest.approx((remaining[at] <= 1000.0).mean(), abs=0.04)
    # Longer stretches are likelier to hold the end.
    longer = EndingSoon.fit(length_m, paths, 3000.0)
    assert np.all(longer.probability(DRIVEN_GRID_M) >= ending.probability(DRIVEN_GRID_M) - 0.02)
    assert longer.probability(3000.0) > ending.probability(3000.0) + 0.1


def test_a_stored_table_is_checked_and_interpolates_in_log_length():
    table = tuple(np.linspace(0.0, 1.0, DRIVEN_GRID_M.shape[0]))
    ending = EndingSoon(1000.0, table)
    assert ending.probability(DRIVEN_GRID_M[10]) == pytest.approx(table[10])
    middle = np.sqrt(DRIVEN_GRID_M[10] * DRIVEN_GRID_M[11])
    assert ending.probability(middle) == pytest.approx(0.5 * (table[10] + table[11]))
    assert ending.probability(1.0) == table[0] and ending.probability(1e9) == table[-1]
    for bad in (table[:-1], (*table[:-1], 1.5), (*table[:-1], float("nan"))):
        with pytest.raises(ValueError):
            EndingSoon(1000.0, bad)
    with pytest.raises(ValueError):
        EndingSoon(0.0, table)
    none = EndingSoon.fit(np.ones(3), [], 500.0)
    assert none.probability(5000.0) == 0.0


def test_the_guess_moves_toward_the_car_by_the_chance_of_ending_soon():
    car, guess = np.array([0.0, 0.0]), np.array([400.0, -200.0])
    np.testing.assert_allclose(pulled_guess(car, guess, 0.0), guess)
    np.testing.assert_allclose(pulled_guess(car, guess, 1.0), car)
    np.testing.assert_allclose(pulled_guess(car, guess, 0.25), [300.0, -150.0])
    cars, guesses = np.zeros((3, 2)), np.tile(guess, (3, 1))
    np.testing.assert_allclose(pulled_guess(cars, guesses, np.array([0.0, 0.5, 1.0])), [guess, guess / 2, car])


def _cases(guess_ahead_m: float) -> tuple[np.ndarray, list[np.ndarray], GuessCases]:
    """Held-out trips on a straight road going east: the car at each fraction, the true end where the trip
    ends, and a guess always ``guess_ahead_m`` ahead of the car."""
    length_m, paths = _trips(600, seed=1)
    trip, fraction, driven, car, guess, true = [], [], [], [], [], []
    for i, path in enumerate(paths[:200]):
        total = float(length_m[path].sum())
        for f in TRIP_FRACTIONS:
            at = f * total
            trip.append(i)
            fraction.append(f)
            driven.append(at)
            car.append([at, 0.0])
            guess.append([at + guess_ahead_m, 0.0])
            true.append([total, 0.0])
    arrays = (np.array(v, dtype=np.float64) for v in (fraction, driven, car, guess, true))
    return length_m, paths, GuessCases(np.array(trip), *arrays)


def test_ratios_are_each_fractions_mean_error_over_the_current_positions():
    _, _, cases = _cases(0.0)
    ratios = cases.ratios(np.zeros(cases.fraction.shape[0]))
    assert list(ratios) == list(TRIP_FRACTIONS)
    assert all(r == pytest.approx(1.0) for r in ratios.values())  # a guess at the car is the current position


def test_the_bound_is_a_high_quantile_of_the_worst_ratio_over_resampled_trips():
    _, _, cases = _cases(800.0)
    q = np.full(cases.fraction.shape[0], 0.3)
    worst, bound = cases.worst_bound(q)
    assert worst == pytest.approx(max(cases.ratios(q).values()))
    assert bound > worst  # resampling can only find worse fractions too
    fewer = GuessCases(*(a[cases.trip < 20] for a in dataclasses.astuple(cases)))
    assert fewer.worst_bound(q[cases.trip < 20])[1] - fewer.worst_bound(q[cases.trip < 20])[0] > bound - worst


def test_the_shortest_stretch_that_never_loses_to_the_current_position_is_chosen():
    length_m, paths, far = _cases(1500.0)  # guesses far ahead: lose near the end unless pulled hard
    chosen = choose_ending(length_m, paths, far)
    stretches = (500, 750, 1000, 1250, 1500, 2000, 3000)
    assert set(chosen.held_out) == {f"{kind}_at_{s}_m" for s in stretches for kind in ("worst", "bound")}
    passing = [s for s in stretches if chosen.held_out[f"bound_at_{s}_m"] <= 1.0]
    assert passing, chosen.held_out
    assert chosen.stretch_m == passing[0]
    assert chosen.held_out["bound_at_500_m"] > 1.0  # the weakest pull is not enough here
    # The pulled guesses of the chosen stretch do what was measured.
    ratios = far.ratios(chosen.probability(far.driven_m))
    assert max(ratios.values()) == pytest.approx(chosen.held_out[f"worst_at_{passing[0]}_m"], abs=0.02)
    # Guesses that are already at the end: the shortest stretch.
    _, _, near = _cases(0.0)
    ahead = dataclasses.replace(near, guess_xy=near.true_xy.copy())
    assert choose_ending(length_m, paths, ahead).stretch_m == 500.0
