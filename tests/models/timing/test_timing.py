"""models.timing: traversal times from fixes, speed profiles, semi-Markov duration moments, route intervals."""

import numpy as np
import pytest

from models.timing.bands import TimeBands, TimeZoneError
from models.timing.durations import DurationMoments, fit_duration_moments, route_duration, trip_pace_variance
from models.timing.profiles import fit_speed_profile
from models.timing.traversals import Traversals, path_positions, piece_traversals, plausible, trace_traversals


def test_bands_are_local_time_and_day_type():
    bands = TimeBands("Europe/Lisbon")
    # 2013-07-01 (a Monday) 05:30 UTC is 06:30 in Lisbon (summer time): weekday morning, not night.
    monday = 1372656600.0
    assert bands.names[bands.band(monday)] == "weekday morning"
    assert TimeBands("UTC").names[TimeBands("UTC").band(monday)] == "weekday night"
    assert bands.names[bands.band(monday - 2 * 86400 - 7200)] == "weekend night"  # Saturday 04:30 local
    assert bands.of([np.nan, monday]).tolist() == [-1, bands.band(monday)]
    with pytest.raises(TimeZoneError, match="Mars/Olympus"):
        TimeBands("Mars/Olympus")


def test_traversal_times_of_a_steady_car_with_a_stop():
    """10 m/s along 8 segments of 100 m, fixes every 5 s, and 30 s standing still halfway along the third:
    the seven segments wholly between the first and last fix take 10 s each, the third 40 s of which 30 s
    standing."""
    length = np.full(8, 100.0)
    path = np.arange(8)
    t = np.arange(0.0, 101.0, 5.0)
    x = np.where(t <= 25.0, 10.0 * t, np.where(t <= 55.0, 250.0, 250.0 + 10.0 * (t - 55.0)))
    got = piece_traversals(length, path, x, t, trip=7)
    assert got.segment.tolist() == [0, 1, 2, 3, 4, 5, 6]
    np.testing.assert_allclose(got.duration_s, [10.0, 10.0, 40.0, 10.0, 10.0, 10.0, 10.0], atol=1e-9)
    np.testing.assert_allclose(got.standing_s, [0.0, 0.0, 30.0, 0.0, 0.0, 0.0, 0.0], atol=1e-9)
    assert (got.trip == 7).all() and plausible(got, length).all()
    # The path passes segment 1 twice: a fix on it is placed at its next passage, never behind.
    twice = np.array([0, 1, 2, 1, 3])
    pos = path_positions(length, twice, np.array([0, 1, 2, 1, 3]), np.array([50.0, 10.0, 10.0, 20.0, 5.0]))
    np.testing.assert_allclose(pos, [50.0, 110.0, 210.0, 320.0, 405.0])


def test_skipped_standing_fixes_become_standing_time():
    """Fixes the matcher skipped as standing still (within STILL_M of the kept fix before) stretch the stop."""
    length = np.full(4, 100.0)
    xy = np.array([[0.0, 0.0], [50.0, 0.0], [150.0, 0.0], [152.0, 0.0], [151.0, 0.0], [250.0, 0.0], [350.0, 0.0]])
    time = np.array([0.0, 5.0, 15.0, 25.0, 35.0, 45.0, 55.0])
    kept = np.array([0, 1, 2, 5, 6])
    segment = np.array([0, 0, 1, -1, -1, 2, 3])
    offset = np.array([10.0, 50.0, 50.0, np.nan, np.nan, 50.0, 50.0])
    got = trace_traversals(length, xy, time, [(np.arange(4), kept)], segment, offset)
    assert got.segment.tolist() == [1, 2]
    assert got.standing_s[0] == pytest.approx(20.0)  # from the fix at 15 s to the last still one at 35 s
    assert got.duration_s[0] == pytest.approx(5.0 + 20.0 + 5.0)


def _planted_traversals(rng, n_segments, posted, slow_factor, segment_factor, band, per_segment, standing=0.0):
    segment = np.repeat(np.arange(n_segments), per_segment)
    moving = posted[segment] * slow_factor * segment_factor[segment] * rng.lognormal(0.0, 0.1, segment.shape[0])
    stand = np.full(segment.shape[0], standing)
    entered = np.full(segment.shape[0], band, dtype=np.float64)
    return Traversals(segment, entered, moving + stand, stand, np.arange(segment.shape[0]))


def test_speed_profile_recovers_planted_factors_and_shrinks_thin_data():
    rng = np.random.default_rng(1)
    m = 40
    posted = rng.uniform(5.0, 30.0, m)
    road_class = np.zeros(m, dtype=np.int64)
    road_class[20:] = 1
    end_control = np.zeros(m, dtype=np.uint8)
    segment_factor = np.ones(m)
    segment_factor[3] = 2.0  # one slow segment among many
    seen = np.r_[np.full(30, 200), np.zeros(10, dtype=int)]  # class 1's last 10 segments never seen
    bands = TimeBands("UTC")
    noon = 12 * 3600.0
    data = _planted_traversals(rng, m, posted, 1.5, segment_factor, noon, seen, standing=4.0)
    profile = fit_speed_profile(posted, road_class, end_control, data, bands, n_classes=2)
    b = bands.band(noon)
    assert profile.traversals.tolist() == seen.tolist()
    ratio = profile.moving_s[:, b] / posted
    assert ratio[3] == pytest.approx(2.0 * 1.5, rel=0.05)
    assert np.median(ratio[:20]) == pytest.approx(1.5 * np.exp(0.005), rel=0.02)
    np.testing.assert_allclose(ratio[30:], ratio[30], rtol=1e-12)  # unseen: the class factor alone
    assert ratio[30] == pytest.approx(1.5, rel=0.03)
    np.testing.assert_allclose(profile.standing_s[:30, b], 4.0, rtol=1e-6)
    # A band without data keeps the class's all-band factor; a segment seen twice moves 2/7 of the way.
    night = bands.band(3 * 3600.0)
    np.testing.assert_allclose(profile.moving_s[:, night], profile.moving_s[:, b], rtol=0.02)
    few = _planted_traversals(rng, m, posted, 1.0, np.full(m, 3.0), noon, np.r_[2, np.zeros(m - 1, dtype=int)])
    thin = fit_speed_profile(posted, road_class, end_control, few, bands, n_classes=2, group_strength=1e9)
    assert thin.moving_s[0, b] / posted[0] == pytest.approx(1.0 + 2.0 / 7.0 * 2.0, rel=0.05)


def test_duration_moments_match_first_and_second_moments_per_feature():
    """Seed 3.4: at the fit, Σ g u = Σ g E[u | g] and Σ g u² = Σ g E[u² | g]; planted cells are recovered."""
    rng = np.random.default_rng(2)
    g = np.column_stack([np.ones(30000), rng.random(30000) < 0.3, rng.random(30000) < 0.5]).astype(float)
    a_true, b_true = np.array([4.0, -1.0, 5.0]), np.array([2.0, -1.2, 3.0])
    mean_true, var_true = DurationMoments(a_true, b_true, 0.0).relative(g)
    u = rng.normal(mean_true, np.sqrt(var_true))
    a, b = fit_duration_moments(g, u)
    mean, var = DurationMoments(a, b, 0.0).relative(g)
    np.testing.assert_allclose(g.T @ u, g.T @ mean, rtol=1e-6)
    np.testing.assert_allclose(g.T @ u**2, g.T @ (mean**2 + var), rtol=1e-6)
    np.testing.assert_allclose(b, b_true, atol=0.15)
    np.testing.assert_allclose(a, a_true, atol=0.3)
    assert np.abs(mean - mean_true).max() < 0.03


def test_route_intervals_cover_with_a_shared_trip_pace():
    """Trips whose parts share a log-normal pace: τ² is recovered by moments, and the 10–90 % interval
    covers ~80 % of trips (~30 % if the shared pace is ignored)."""
    rng = np.random.default_rng(3)
    tau2, n_trips, parts = 0.09, 3000, 40
    mu = rng.uniform(5.0, 40.0, (n_trips, parts))
    r = rng.lognormal(-tau2 / 2, np.sqrt(tau2), n_trips)
    u = rng.normal(1.0, 0.5, (n_trips, parts))
    observed = r * (mu * u).sum(axis=1)
    within = (mu**2 * 0.25).sum(axis=1) / mu.sum(axis=1) ** 2
    estimate = trip_pace_variance(observed, mu.sum(axis=1), within)
    assert estimate == pytest.approx(tau2, rel=0.15)
    covered, naive = [], []
    for k in range(n_trips):
        for pace, into in ((estimate, covered), (0.0, naive)):
            _, (low, high) = route_duration(mu[k], mu[k] ** 2 * 0.25, pace, (0.1, 0.9))
            into.append(low <= observed[k] <= high)
    assert 0.77 <= np.mean(covered) <= 0.83
    assert np.mean(naive) < 0.5


def test_pace_posterior_learns_from_the_part_driven():
    """A trip that took 1.5 × its expected time so far is expected to stay slow, more so the more it has
    driven; with no shared pace (τ² = 0) nothing is learned; the prior has mean pace 1."""
    from models.timing.durations import prior_pace
    from models.timing.remaining import pace_posterior

    tau2 = 0.1
    short = pace_posterior(tau2, 150.0, 100.0, within=0.3)
    long = pace_posterior(tau2, 1500.0, 1000.0, within=0.01)
    assert 0.0 < np.exp(short.mean) < np.exp(long.mean) < 1.5
    assert long.var < short.var < tau2
    assert pace_posterior(0.0, 150.0, 100.0, 0.3).mean == 0.0
    prior = prior_pace(tau2)
    assert np.exp(prior.mean + prior.var / 2) == pytest.approx(1.0)


def test_mixture_quantiles_match_sampling():
    from models.timing.remaining import mixture_quantiles

    rng = np.random.default_rng(4)
    weights = np.array([0.2, 0.5, 0.3])
    mu, sigma = np.log([100.0, 300.0, 900.0]), np.array([0.2, 0.3, 0.1])
    pick = rng.choice(3, 200000, p=weights)
    sample = np.exp(rng.normal(mu[pick], sigma[pick]))
    got = mixture_quantiles(weights, mu, sigma, (0.1, 0.5, 0.9), grid=2048)
    np.testing.assert_allclose(got, np.quantile(sample, [0.1, 0.5, 0.9]), rtol=0.02)
