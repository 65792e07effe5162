"""The learned travel-time model of a network: a speed profile and the semi-Markov duration moments, fitted
together from traversals (``fit_travel_times``), giving each segment's duration mean and variance per band."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from models.network.features import travel_time_s
from models.network.roads import ROAD_CLASSES, RoadNetwork
from models.timing.bands import TimeBands
from models.timing.durations import (
    DurationMoments,
    duration_features,
    fit_duration_moments,
    route_duration,
    trip_pace_variance,
)
from models.timing.profiles import SpeedProfile, fit_speed_profile
from models.timing.traversals import Traversals


@dataclass(frozen=True, eq=False)
class TravelTimes:
    """``profile`` (expected times), ``moments`` (their spread) and ``features`` (m, q): each segment's
    duration features."""

    profile: SpeedProfile
    moments: DurationMoments
    features: NDArray[np.float64]
    _by_band: dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]] = field(
        default_factory=dict, init=False, repr=False
    )

    @property
    def bands(self) -> TimeBands:
        return self.profile.bands

    def segment_moments(self, band: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(mean_s, variance_s2) (m,): each whole segment's duration in ``band`` (seed 3.4: μ·E[u], μ²·Var[u]);
        computed once per band, read-only."""
        found = self._by_band.get(band)
        if found is None:
            mu = self.profile.time_s(band)
            mean, var = self.moments.relative(self.features)
            found = (mu * mean, mu**2 * var)
            for array in found:
                array.setflags(write=False)
            self._by_band[band] = found
        return found

    def route(
        self,
        expected_s: NDArray[np.float64],
        variance_s2: NDArray[np.float64],
        quantiles: tuple[float, ...] = (0.1, 0.9),
    ) -> tuple[float, NDArray[np.float64]]:
        """Mean and quantiles of a route whose parts have these means and variances (``route_duration``)."""
        return route_duration(expected_s, variance_s2, self.moments.tau2, quantiles)


def _per_trip(trip: NDArray[np.int64], *values: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    _, inverse = np.unique(trip, return_inverse=True)
    return [np.bincount(inverse, weights=v).astype(np.float64) for v in values]


def fit_travel_times(
    network: RoadNetwork, traversals: Traversals, bands: TimeBands, *, rng: np.random.Generator, folds: int = 2
) -> TravelTimes:
    """Fit the profile on all ``traversals`` (plausible ones, ``traversals.plausible``) and the duration moments
    and the trip pace τ² on relative durations cross-fitted by trip (each fold's u against a profile fitted
    without it: in-sample u would be too close to 1 and the intervals too narrow). The prior is the network's
    free-flow times (``models.network.features.travel_time_s``).
    """
    posted_s, road_class, end_control = travel_time_s(network), network.road_class, network.end_control

    def profile_of(mask: NDArray[np.bool_]) -> SpeedProfile:
        return fit_speed_profile(
            posted_s, road_class, end_control, traversals.subset(mask), bands, n_classes=len(ROAD_CLASSES)
        )

    features = duration_features(network.length_m, end_control)
    trips = np.unique(traversals.trip)
    fold_of_trip: NDArray[np.int64] = np.asarray(rng.integers(0, folds, trips.shape[0]), dtype=np.int64)
    fold = fold_of_trip[np.searchsorted(trips, traversals.trip)]
    band = bands.of(traversals.entered_at)
    expected = np.zeros(traversals.n)
    for f in range(folds):
        held = fold == f
        if held.all():  # a single trip: nothing to hold it out against but the posted times
            expected[held] = posted_s[traversals.segment[held]]
            continue
        other = profile_of(~held)
        expected[held] = (
            other.moving_s[traversals.segment[held], band[held]]
            + other.standing_s[traversals.segment[held], band[held]]
        )
    g = features[traversals.segment]
    a, b = fit_duration_moments(g, traversals.duration_s / expected)
    mean, var = DurationMoments(a, b, 0.0).relative(g)
    observed, total, spread = _per_trip(traversals.trip, traversals.duration_s, expected * mean, expected**2 * var)
    tau2 = trip_pace_variance(observed, total, spread / total**2)
    return TravelTimes(profile_of(np.ones(traversals.n, dtype=bool)), DurationMoments(a, b, tau2), features)


def travel_times_arrays(model: TravelTimes) -> dict[str, NDArray]:
    """The arrays that store ``model`` (its bands are stored beside them: ``TimeBands`` fields)."""
    return {
        **model.profile.arrays(),
        "a": model.moments.a,
        "b": model.moments.b,
        "tau2": np.array([model.moments.tau2]),
        "strengths": np.array([model.profile.segment_strength, model.profile.group_strength]),
    }


def travel_times_from_arrays(
    arrays: dict[str, NDArray], bands: TimeBands, length_m: NDArray[np.float64], end_control: NDArray[np.integer]
) -> TravelTimes:
    """The inverse of ``travel_times_arrays`` for the network whose (m,) ``length_m``/``end_control`` are given."""
    profile = SpeedProfile(
        bands=bands,
        moving_s=arrays["moving_s"],
        standing_s=arrays["standing_s"],
        traversals=arrays["traversals"],
        class_factor=arrays["class_factor"],
        segment_strength=float(arrays["strengths"][0]),
        group_strength=float(arrays["strengths"][1]),
    )
    if profile.n_segments != length_m.shape[0]:
        raise ValueError(f"the model has {profile.n_segments} segments, the network {length_m.shape[0]}")
    moments = DurationMoments(arrays["a"], arrays["b"], float(arrays["tau2"][0]))
    return TravelTimes(profile, moments, duration_features(length_m, end_control))
