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
