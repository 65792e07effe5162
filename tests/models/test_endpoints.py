"""Route endpoints as points on segments: candidates on both directions, the choice among them, trimming."""

import numpy as np
import pytest

from models.matching.candidates import SegmentGeometryIndex
from models.matching.endpoints import (
    best_route,
    endpoint_candidates,
    points_and_bearings,
    segment_costs,
    trimmed_polyline,
    trimmed_sum,
)
from models.network.geo import initial_bearing_deg, offset_lonlat
from models.network.planning import RoutePlanner, profile_turn_costs
from tests.models.tiny import ORIGIN, network_from_links, two_way

# A two-way street A–B–C–D of 200 m blocks, west to east, and a one-way side street B→E north of B.
NODES = {"A": (0.0, 0.0), "B": (200.0, 0.0), "C": (400.0, 0.0), "D": (600.0, 0.0), "E": (200.0, 200.0)}
LINKS = [*two_way("A", "B"), *two_way("B", "C"), *two_way("C", "D"), ("B", "E", {"oneway": True})]


@pytest.fixture(scope="module")
def street():
    network, _, segment = network_from_links(NODES, LINKS)
    index = SegmentGeometryIndex(network)
    cost = profile_turn_costs(network, "shortest", network.length_m)
    return network, segment, index, RoutePlanner(network, cost, landmarks=0), segment_costs(network, cost)


def at(east, north):
    lon, lat = offset_lonlat(*ORIGIN, np.array(east), np.array(north))
    return float(lon), float(lat)


def test_both_directions_are_candidates_each_the_projection(street):
    _, segment, index, _, _ = street
    found = endpoint_candidates(index, *at(50.0, 2.0), 200.0)
    by_segment = {e.segment: e for e in found}
    assert {segment[("A", "B")], segment[("B", "A")]} <= set(by_segment)
    forward, backward = by_segment[segment[("A", "B")]], by_segment[segment[("B", "A")]]
    assert forward.distance_m == pytest.approx(2.0, abs=0.2)
    assert forward.offset_m == pytest.approx(50.0, abs=1.0) and backward.offset_m == pytest.approx(150.0, abs=1.0)
    assert forward.bearing_deg == pytest.approx(90.0, abs=1.0)
    # A bearing keeps only the segments heading that way.
    westward = endpoint_candidates(index, *at(50.0, 2.0), 200.0, bearing=270.0)
    assert {e.segment for e in westward} == {segment[("B", "A")]}
    # Heading north, the nearest road that way is the side street, 150 m off; within 100 m there is none.
    assert [e.segment for e in endpoint_candidates(index, *at(50.0, 2.0), 200.0, bearing=0.0)] == [segment[("B", "E")]]
    assert endpoint_candidates(index, *at(50.0, 2.0), 100.0, bearing=0.0) == []


def test_the_route_takes_the_direction_that_needs_no_u_turn_and_runs_point_to_point(street):
    network, segment, index, planner, along = street
    origins = endpoint_candidates(index, *at(50.0, 2.0), 200.0)
    destinations = endpoint_candidates(index, *at(450.0, -2.0), 200.0)
    chosen = best_route(planner, origins, destinations, along)
    assert chosen.origin.segment == segment[("A", "B")] and chosen.destination.segment == segment[("C", "D")]
    assert list(chosen.route.segments) == [segment[("A", "B")], segment[("B", "C")], segment[("C", "D")]]
    # 150 m left of A→B, 200 m of B→C, 50 m of C→D; the cost is that distance too.
    assert trimmed_sum(network, network.length_m, chosen.route.segments, chosen.origin, chosen.destination) == (
        pytest.approx(400.0, abs=2.0)
    )
    assert chosen.cost == pytest.approx(400.0, abs=2.0)
    line = trimmed_polyline(network, chosen.route.segments, chosen.origin, chosen.destination)
    assert np.allclose(line[0], chosen.origin.lonlat) and np.allclose(line[-1], chosen.destination.lonlat)
    # A caller heading west starts on B→A and has to turn back.
    west = endpoint_candidates(index, *at(50.0, 2.0), 200.0, bearing=270.0)
    turned = best_route(planner, west, destinations, along)
    assert turned.route.segments[0] == segment[("B", "A")] and turned.cost > chosen.cost + 90.0


def test_on_one_segment_ahead_needs_no_turn_and_behind_goes_round(street):
    network, segment, index, planner, along = street
    ab = segment[("A", "B")]
    start = [e for e in endpoint_candidates(index, *at(50.0, 1.0), 200.0) if e.segment == ab]
    ahead = [e for e in endpoint_candidates(index, *at(120.0, 1.0), 200.0) if e.segment == ab]
    behind = [e for e in endpoint_candidates(index, *at(20.0, 1.0), 200.0) if e.segment == ab]
    same = best_route(planner, start, ahead, along)
    assert list(same.route.segments) == [ab] and same.cost == pytest.approx(70.0, abs=2.0)
    assert trimmed_sum(network, network.length_m, same.route.segments, same.origin, same.destination) == (
        pytest.approx(70.0, abs=2.0)
    )
    around = best_route(planner, start, behind, along)  # the only way back onto A→B: a U-turn at B, back to A
    assert around.route.segments[0] == ab and around.route.segments[-1] == ab and len(around.route.segments) >= 3
    assert around.cost == pytest.approx(150.0 + 200.0 + 20.0, abs=3.0)


def test_one_search_from_every_origin_candidate_finds_the_cheapest_pair():
    # Brute force: every origin × destination candidate pair priced one by one, as the price is defined.
    from models.network.features import travel_time_s
    from models.network.synthetic import synthetic_city

    network, _ = synthetic_city(1500, np.random.default_rng(8))
    index = SegmentGeometryIndex(network)
    rng = np.random.default_rng(9)
    along = travel_time_s(network)
    for costs in (
        profile_turn_costs(network, "fastest", along),
        rng.uniform(-0.2, 1.0, network.n_turns) + along[network.turn_targets] / 30,
    ):
        try:
            planner = RoutePlanner(network, costs, landmarks=0)
        except Exception:  # a negative cycle: not a cost vector a server would have
            continue
        tried = 0
        for _ in range(25):
            a, b = network.node_lonlat[rng.integers(0, network.node_lonlat.shape[0], 2)]
            origins = endpoint_candidates(index, *(a + rng.normal(0, 2e-4, 2)), 60.0)
            destinations = endpoint_candidates(index, *(b + rng.normal(0, 2e-4, 2)), 60.0)
            if not origins or not destinations:
                continue
            tried += 1
            found = best_route(planner, origins, destinations, along, snap_weight=0.01)
            brute = np.inf
            for o in origins:
                for d in destinations:
                    single = best_route(planner, [o], [d], along, snap_weight=0.01)
                    brute = min(brute, single.cost)
            assert found.cost == pytest.approx(brute, rel=1e-9, abs=1e-9)
        assert tried >= 10


def test_points_along_segments_interpolate_their_polylines_by_length():
    # Against np.interp over each polyline's cumulative (locally scaled) length, on the synthetic city's bent
    # three-point segments: offsets inside, at both ends, past them (clamped), one call for all of them.
    from models.network.synthetic import synthetic_city

    network, _ = synthetic_city(1500, np.random.default_rng(8))
    rng = np.random.default_rng(10)
    segments = rng.integers(0, network.n_segments, 400)
    length = network.length_m[segments]
    offsets = rng.uniform(0.0, 1.0, 400) * length
    offsets[:20], offsets[20:40], offsets[40:60], offsets[60:80] = 0.0, length[20:40], -5.0, length[60:80] + 5.0
    points, bearings = points_and_bearings(network, segments, offsets)
    assert points.shape == (400, 2) and bearings.shape == (400,)
    for k, (s, offset) in enumerate(zip(segments, offsets, strict=True)):
        line = network.geometry(int(s))
        step = np.hypot(np.diff(line[:, 0]) * np.cos(np.radians(line[:-1, 1])), np.diff(line[:, 1]))
        along = np.concatenate([[0.0], np.cumsum(step)]) / step.sum()
        target = min(max(offset / network.length_m[s], 0.0), 1.0)
        expected = [np.interp(target, along, line[:, 0]), np.interp(target, along, line[:, 1])]
        assert points[k] == pytest.approx(expected, abs=1e-12)
        piece = min(int(np.searchsorted(along, target, side="right")) - 1, line.shape[0] - 2)
        assert bearings[k] == pytest.approx(float(initial_bearing_deg(*line[piece], *line[piece + 1])), abs=1e-9)
    assert points_and_bearings(network, np.zeros(0, dtype=np.int64), np.zeros(0))[0].shape == (0, 2)
