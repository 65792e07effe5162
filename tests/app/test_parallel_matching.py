import numpy as np
import pytest

from app.matching import match_traces
from models.evaluation.drivers import render_gps, sample_od_pairs
from models.matching.trace import Trace
from models.network.features import travel_time_s
from models.network.planning import RoutePlanner
from models.network.synthetic import synthetic_city


def test_worker_processes_give_the_serial_results_in_order():
    rng = np.random.default_rng(11)
    network, _ = synthetic_city(3000, rng)
    planner = RoutePlanner(network, travel_time_s(network)[network.turn_targets])
    traces = []
    for k, (origin, goal) in enumerate(sample_od_pairs(network, 40, rng, min_distance_m=1200.0)):
        path = planner.route(int(origin), int(goal)).segments
        traces.append(Trace(f"t{k}", render_gps(network, path, rng, sigma_m=10.0, interval_s=15.0), "u"))
    serial = list(match_traces(network, traces, workers=1))
    parallel = list(match_traces(network, traces, workers=2, chunk=4))
    assert len(parallel) == len(traces)
    for a, b in zip(serial, parallel, strict=True):
        assert [p.segments.tolist() for p in a.pieces] == [p.segments.tolist() for p in b.pieces]
        np.testing.assert_array_equal(a.point_segment, b.point_segment)


def test_workers_must_be_positive():
    network, _ = synthetic_city(500, np.random.default_rng(1))
    with pytest.raises(ValueError, match="workers"):
        list(match_traces(network, [], workers=0))


def test_a_trace_that_breaks_stores_its_longest_piece_as_the_trip_and_the_others_as_pieces():
    """Two drives glued by a jump no car makes: the longer is the trip (every raw point), the shorter a piece
    with its own points and path (for route learning, not destinations); a piece too short to teach a choice
    is not stored."""
    from app.io.traces import PIECE, TRIP
    from app.matching import MIN_PIECE_SEGMENTS, trips_to_store
    from models.matching.hmm import MapMatcher

    rng = np.random.default_rng(12)
    network, _ = synthetic_city(3000, rng)
    planner = RoutePlanner(network, travel_time_s(network)[network.turn_targets])
    (a, b), (c, d) = sample_od_pairs(network, 2, rng, min_distance_m=2500.0)
    first, second = planner.route(int(a), int(b)).segments, planner.route(int(c), int(d)).segments[:6]
    long = render_gps(network, first, rng, sigma_m=4.0, interval_s=5.0)
    short = render_gps(network, second, rng, sigma_m=4.0, interval_s=5.0)
    short[:, 2] += long[-1, 2] + 1.0  # a second later, far away
    points = np.concatenate([long, short])
    matcher = MapMatcher(network)
    matched = matcher.match(Trace("t", points, "u"))
    assert matched.breaks == 1 and len(matched.pieces) == 2
    stored = trips_to_store(Trace("t", points, "u"), matched, user="u", external_id="t", source="csv", kind=TRIP)
    assert [(s.external_id, s.kind, s.breaks) for s in stored] == [("t", TRIP, 1), ("t#2", PIECE, 0)]
    assert stored[0].segment_path == matched.segments.tolist() and len(stored[0].points) == points.shape[0]
    piece = matched.pieces[1]
    assert stored[1].segment_path == piece.segments.tolist() and len(piece.segments) >= MIN_PIECE_SEGMENTS
    first_point, last_point = int(piece.point_indices[0]), int(piece.point_indices[-1])
    assert stored[1].points == points[first_point : last_point + 1].tolist()
    # The same break with only two points of the second drive: nothing to learn from them, only the trip is stored.
    glued = np.concatenate([long, short[:2]])
    one = matcher.match(Trace("t", glued, "u"))
    assert one.breaks == 1 and len(one.pieces[1].segments) < MIN_PIECE_SEGMENTS
    assert [s.kind for s in trips_to_store(Trace("t", glued, "u"), one, user="u", external_id="t", source="csv",
                                           kind=TRIP)] == [TRIP]  # fmt: skip
