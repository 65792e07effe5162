"""The travel-times job on simulated GPS traces: drivers at 60–100 % of the posted speeds, each trip at its
own pace, in traffic 1.5 × slower still, fixes every 15 s."""

import numpy as np
import pytest

from app.catalog import register_current_network
from app.db import queries
from app.db.engine import transaction
from app.io.artifacts import decode_travel_times as decode
from app.io.artifacts import save_network
from app.jobs.speeds import TravelTimesError, build_travel_times
from models.evaluation.drivers import render_gps, sample_od_pairs
from models.network.features import travel_time_s
from models.network.planning import RoutePlanner
from models.network.synthetic import synthetic_city
from models.timing.bands import TimeBands


def test_travel_times_are_learned_checked_stored_and_activated(database, tmp_path):
    _, factory = database
    rng = np.random.default_rng(31)
    network, _ = synthetic_city(1500, rng)
    save_network(tmp_path, "town", network)
    planner = RoutePlanner(network, travel_time_s(network)[network.turn_targets])
    stored = []
    for i, (origin, goal) in enumerate(sample_od_pairs(network, 80, rng, min_distance_m=1200.0)):
        path = planner.route(int(origin), int(goal)).segments
        points = render_gps(network, path, rng, sigma_m=5.0, interval_s=10.0)
        points[:, 2] = 1.7e9 + 600.0 * i + 1.5 * points[:, 2]  # traffic: 1.5 × slower than the drivers want
        stored.append(queries.NewTrip("driver", f"t{i}", "simulated", points.tolist(), path.tolist(), 1.0, 0))
    with transaction(factory) as session:
        with pytest.raises(TravelTimesError, match="no stored trips with timed points"):
            register_current_network(session, tmp_path, "town")
            session.commit()
            build_travel_times(factory, tmp_path, "town", timezone="UTC")
    with transaction(factory) as session:
        row = register_current_network(session, tmp_path, "town")
        queries.upsert_users(session, rows=[("driver", "default", {})])
        queries.add_trips(session, network=row, trips=stored)
    seen: list[str] = []
    metrics = build_travel_times(
        factory, tmp_path, "town", timezone="UTC", workers=1, progress=lambda f, m: seen.append(m)
    )
    assert seen[-1] == "stored" and any("(80/80 trips)" in m for m in seen)
    assert metrics["trips"] == 80 and metrics["held_out_trips"] == 16
    # Slower than posted by 1.5 / U(0.6, 1) ≈ 1.9 on average: learned, and far better than posted speeds.
    assert 1.7 < metrics["posted_factor"] < 2.1
    assert metrics["error_ratio_to_posted"] < 0.6, metrics
    assert 0.5 <= metrics["interval_10_90_coverage"] <= 1.0
    with transaction(factory) as session:
        (only,) = queries.list_travel_times(session, network_id=row.id)
        assert only.active and only.id == metrics["id"] == queries.active_travel_times_id(session, network_id=row.id)
        model = decode(only.model, TimeBands(only.timezone, tuple(only.hour_edges)), network)
    mean, var = model.segment_moments(0)
    assert mean.shape == (network.n_segments,) and (mean > 0).all() and (var > 0).all()
    # Rebuilding stores a new row and makes it the only active one.
    again = build_travel_times(factory, tmp_path, "town", timezone="Europe/Lisbon", workers=1)
    with transaction(factory) as session:
        rows = queries.list_travel_times(session, network_id=row.id)
        assert [r.id for r in rows if r.active] == [again["id"]] and len(rows) == 2
