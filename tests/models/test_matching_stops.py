"""Map matching through long stops and off-map detours at 1 Hz: one piece per drive, the whole path, batch and
online alike (``models.evaluation.stops`` draws the drives: a parked phone's drift and multipath jumps, a car
park the map lacks, a lane off the map and back)."""

from __future__ import annotations

import numpy as np
import pytest

from models.evaluation.metrics import route_match
from models.evaluation.stops import Detour, Stop, drive_with_stops, drives_without_u_turns
from models.matching.hmm import MapMatcher, OnlineMatcher
from models.matching.trace import Trace
from models.network.synthetic import synthetic_city

#: (town, what happens on the way): stops of 5, 15 and 45 minutes standing on the road in the default city (110 m
#: blocks: a drifting fix often lands near another street), the same in a car park 100 m off the road where
#: there is room for one (400 m blocks), and lanes off the map of 30–60 fixes out and back
CASES = [
    *[("dense", {"stops": (Stop(minutes), Stop(1.0))}) for minutes in (5, 15, 45)],
    *[("sparse", {"stops": (Stop(minutes, wander_m=100.0),)}) for minutes in (5, 15, 45)],
    *[("sparse", {"detours": (Detour(fixes, reach_m=150.0),)}) for fixes in (30, 45, 60)],
]


@pytest.fixture(scope="module")
def towns():
    out = {}
    for name, block in (("dense", 110.0), ("sparse", 400.0)):
        network, _ = synthetic_city(2500, np.random.default_rng(41), block_m=block)
        out[name] = (network, MapMatcher(network))
    return out


@pytest.mark.parametrize(
    ("town", "events"), CASES, ids=[f"{t}-{sorted(e)[0]}-{i % 3}" for i, (t, e) in enumerate(CASES)]
)
def test_a_drive_through_a_long_stop_or_an_off_map_detour_is_one_piece_with_its_whole_path(towns, town, events):
    """One piece, batch and online identical, ≥ 99 % of the path's length on average, and on every drive as
    much of it as the same drive without the stop or detour recovers (the drive's ends are matched alike)."""
    network, matcher = towns[town]
    rng = np.random.default_rng(len(CASES) * 7 + CASES.index((town, events)))
    recovered = []
    for path in drives_without_u_turns(network, 4, rng):
        points = drive_with_stops(network, path, rng, **events)
        result = matcher.match(Trace("drive", points))
        assert result.breaks == 0 and len(result.pieces) == 1, result.break_points
        online = OnlineMatcher(matcher)
        for lon, lat, t in points:
            online.push(lon, lat, t)
        assert online.break_points == []
        finished = online.finish()
        np.testing.assert_array_equal(finished.segments, result.segments)
        np.testing.assert_array_equal(finished.point_segment, result.point_segment)
        plain = matcher.match(Trace("plain", drive_with_stops(network, path, rng)))
        recovered.append(route_match(network.length_m, path, result.segments))
        assert recovered[-1] >= route_match(network.length_m, path, plain.segments) - 0.02
    assert len(recovered) == 4 and np.mean(recovered) >= 0.99, recovered
