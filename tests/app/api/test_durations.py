"""Durations over the API: posted speeds until a travel-time model is active, then learned times per time
band (depart_at), their 10–90 % interval, the fastest profile on them, and live trips' remaining times."""

from __future__ import annotations

import numpy as np

from app.db import queries
from app.db.engine import transaction
from app.io.artifacts import encode_travel_times
from models.network.features import travel_time_s
from models.network.roads import ROAD_CLASSES
from models.timing.bands import TimeBands
from models.timing.durations import DurationMoments, duration_features
from models.timing.model import TravelTimes
from models.timing.profiles import SpeedProfile
from tests.app.api.test_api import routes_between

#: 2027-01-05 (a Tuesday) 08:00 and 03:00 UTC
MORNING, NIGHT = 1799136000, 1799118000


def _store(world, moving_s):
    """Store a planted travel-time model (UTC bands; moving times (m, B), u with mean 1, sd 0.2) as active."""
    network = world.network
    bands = TimeBands("UTC")
    profile = SpeedProfile(
        bands=bands,
        moving_s=moving_s,
        standing_s=np.zeros_like(moving_s),
        traversals=np.ones(network.n_segments, dtype=np.int64),
        class_factor=np.ones((len(ROAD_CLASSES), bands.n_bands)),
        segment_strength=5.0,
        group_strength=20.0,
    )
    q = len(duration_features(network.length_m, network.end_control)[0])
    b = np.zeros(q)
    b[0] = 1.0 / (2 * 0.04)
    a = 2 * b  # mean a/(2b) = 1, variance 1/(2b) = 0.04
    model = TravelTimes(profile, DurationMoments(a, b, 0.01), duration_features(network.length_m, network.end_control))
    with transaction(world.factory) as session:
        row = queries.store_travel_times(
            session,
            network_id=world.network_id,
            timezone="UTC",
            hour_edges=list(bands.hour_edges),
            model=encode_travel_times(model),
            metrics={},
        )
        return row.id


def test_durations_are_posted_then_learned_by_band_with_intervals(world, client):
    posted = routes_between(world, client, profile="fastest", depart_at=MORNING)
    assert posted["durations"] == {"source": "posted", "travel_times_id": None, "band": None, "depart_at": MORNING}
    (fast,) = posted["routes"]
    assert fast["duration_interval_s"] is None
    # A model where mornings take twice the posted time, nights the posted time, and the posted-fastest route's
    # inner segments are ten times slower in the morning: the fastest route goes round them then.
    seconds = travel_time_s(world.network)
    bands = TimeBands("UTC")
    moving = np.repeat(seconds[:, None], bands.n_bands, axis=1)
    morning = bands.band(MORNING)
    moving[:, morning] *= 2.0
    inner = np.asarray(fast["segments"][1:-1])
    moving[inner, morning] *= 10.0
    row_id = _store(world, moving)
    night = routes_between(world, client, profile="fastest", depart_at=NIGHT)
    assert night["durations"] == {
        "source": "learned",
        "travel_times_id": row_id,
        "band": "weekday night",
        "depart_at": NIGHT,
    }
    (at_night,) = night["routes"]
    assert at_night["segments"] == fast["segments"]
    assert abs(at_night["duration_s"] - fast["duration_s"]) <= 0.2 + 1e-6 * fast["duration_s"]
    low, high = at_night["duration_interval_s"]
    assert low < at_night["duration_s"] < high
    later = routes_between(world, client, profile="fastest", depart_at=MORNING)
    assert later["durations"]["band"] == "weekday morning"
    (in_morning,) = later["routes"]
    assert in_morning["segments"] != fast["segments"] and not set(in_morning["segments"][1:-1]) & set(inner.tolist())
    # Its duration is its own route's learned morning time: at least twice the posted one.
    assert in_morning["duration_s"] > 1.5 * fast["duration_s"]
    personal = routes_between(world, client, depart_at=MORNING)
    (route,) = personal["routes"]
    assert route["duration_interval_s"][0] < route["duration_s"] < route["duration_interval_s"][1]


def test_live_trips_give_remaining_times_and_arrivals(world, client):
    with transaction(world.factory) as session:
        learned = queries.active_travel_times_id(session, network_id=world.network_id)
    if learned is None:  # run on its own
        bands = TimeBands("UTC")
        _store(world, np.repeat(travel_time_s(world.network)[:, None], bands.n_bands, axis=1))
    trip = world.fresh_trips[1]
    points = world.timed_points(trip, start=MORNING)
    trip_id = world.start_trip(client)
    half = points[: len(points) // 2]
    payload = [{"seq": i, "lon": p[0], "lat": p[1], "t": p[2]} for i, p in enumerate(half)]
    response = client.post(f"/v1/trips/{trip_id}/points", json={"points": payload, "k": 3}, headers=world.headers())
    assert response.status_code == 200, response.text
    body = response.json()
    timed = [d for d in body["destinations"] if d["remaining_s"] is not None]
    assert timed, body["destinations"]
    for place in timed:
        low, high = place["remaining_interval_s"]
        assert 0.0 <= low <= place["remaining_s"] <= high
        assert place["arrival_at"] == round(half[-1][2] + place["remaining_s"], 1)
    # A prediction from the same points answers the same places, remaining times and arrivals.
    predicted = client.post(
        "/v1/destinations/predict",
        json={"user_id": world.user, "points": [list(p) for p in half], "k": 3},
        headers=world.headers(world.client_key),
    )
    assert predicted.status_code == 200, predicted.text
    assert predicted.json()["destinations"] == body["destinations"]
    assert predicted.json()["matched"] == body["matched"]
