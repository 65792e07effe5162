import os

import numpy as np
import polyline
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.api import create_app
from app.db.tables import LivePoint, LiveTrip, Trip
from app.jobs.worker import run_worker
from models.evaluation.drivers import render_gps
from models.evaluation.metrics import route_match
from models.maxent.margin import MARGIN, spectral_radius_bound
from models.network.features import FEATURE_SET_VERSION, travel_time_s
from models.network.planning import RoutePlanner


def lonlat(world, segment, end=False):
    point = world.network.geometry(int(segment))[-1 if end else 0]
    return f"{point[0]:.7f},{point[1]:.7f}"


def od(world, k=0):
    trip = world.fresh_trips[k]
    return trip, lonlat(world, trip[0]), lonlat(world, trip[-1], end=True)


def routes_between(world, client, **params):
    """``GET /v1/routes`` between the first fresh trip's ends for the world's user (a 200): the answer."""
    _, origin, destination = od(world)
    response = client.get(
        "/v1/routes",
        params={"origin": origin, "destination": destination, "user_id": world.user, **params},
        headers=world.headers(world.client_key),
    )
    assert response.status_code == 200, response.text
    return response.json()


def test_routes_are_connected_most_probable_first_and_personalised(world, client):
    _, origin, destination = od(world)
    body = routes_between(world, client, alternatives=3)
    assert body["weights"]["scope"] == "user" and body["weights"]["key"] == world.user
    routes = body["routes"]
    probabilities = [r["probability"] for r in routes]
    assert probabilities == sorted(probabilities, reverse=True)
    assert all(0.0 < p <= 1.0 for p in probabilities) and sum(probabilities) <= 1.0 + 1e-5  # 6 significant digits
    first, last = body["waypoints"][0]["segment_id"], body["waypoints"][1]["segment_id"]
    for route in routes:
        segments = np.asarray(route["segments"])
        assert segments[0] == first and segments[-1] == last
        world.network.path_turns(segments)  # raises unless consecutive segments are joined by turns
        # Routes run from the projected origin to the projected destination: whole segments in between, the
        # driven share of the first and last.
        whole = float(world.network.length_m[segments].sum())
        ends = float(world.network.length_m[segments[0]] + world.network.length_m[segments[-1]])
        assert whole - ends - 0.1 <= route["distance_m"] <= whole + 0.1
        assert route["geometry"]["type"] == "LineString"
        line = np.asarray(route["geometry"]["coordinates"])
        assert np.allclose(line[0], body["waypoints"][0]["location"], atol=2e-6)
        assert np.allclose(line[-1], body["waypoints"][1]["location"], atol=2e-6)
    assert all(w["distance_m"] < 1.0 for w in body["waypoints"])  # the requested points lie on the road
    encoded = client.get(
        "/v1/routes",
        params={"origin": origin, "destination": destination, "user_id": world.user, "geometry": "polyline6"},
        headers=world.headers(),
    ).json()["routes"][0]
    decoded = polyline.decode(encoded["geometry"], 6)
    assert np.allclose([(lon, lat) for lat, lon in decoded], routes[0]["geometry"]["coordinates"], atol=2e-6)
    five = client.get(
        "/v1/routes",
        params={"origin": origin, "destination": destination, "user_id": world.user, "geometry": "polyline"},
        headers=world.headers(),
    ).json()["routes"][0]
    decoded = np.array([(lon, lat) for lat, lon in polyline.decode(five["geometry"], 5)])
    line = np.array(routes[0]["geometry"]["coordinates"])
    assert decoded[0] == pytest.approx(line[0], abs=6e-6) and decoded[-1] == pytest.approx(line[-1], abs=6e-6)
    assert len(decoded) <= len(line)  # points that round to the one before at 5 decimals are left out
    fastest = client.get(
        "/v1/routes",
        params={"origin": origin, "destination": destination, "user_id": world.user, "profile": "fastest"},
        headers=world.headers(),
    ).json()["routes"][0]
    assert fastest["duration_s"] <= routes[0]["duration_s"] + 1e-6


def test_unknown_users_get_group_or_population_weights_and_say_so(world, client):
    _, origin, destination = od(world)
    stranger = client.get(
        "/v1/routes", params={"origin": origin, "destination": destination, "user_id": "stranger"},
        headers=world.headers(world.open_key),
    )  # fmt: skip
    assert stranger.status_code == 200 and stranger.json()["weights"]["scope"] == "population"


def test_path_density_visits_the_origin_and_destination_at_least_once(world, client):
    _, origin, destination = od(world, 1)
    response = client.get(
        "/v1/path-density",
        params={"origin": origin, "destination": destination, "user_id": world.user, "min_probability": 0.001},
        headers=world.headers(world.client_key),
    )
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["type"] == "FeatureCollection" and body["features"]
    visits = {f["properties"]["segment_id"]: f["properties"]["expected_visits"] for f in body["features"]}
    # Every path starts at the origin and ends at the destination; loops may come back to either.
    assert 1.0 - 1e-6 <= visits[body["properties"]["origin_segment"]] < 1.5
    assert 1.0 - 1e-6 <= visits[body["properties"]["destination_segment"]] < 1.5
    assert min(visits.values()) >= 0.001


def test_destination_prediction_returns_a_distribution_over_places(world, client):
    trip = world.fresh_trips[2]
    points = world.timed_points(trip[: len(trip) * 2 // 3])
    response = client.post(
        "/v1/destinations/predict", json={"user_id": world.user, "points": points, "k": 4},
        headers=world.headers(world.client_key),
    )  # fmt: skip
    assert response.status_code == 200, response.text
    body = response.json()
    probabilities = [d["probability"] for d in body["destinations"]]
    assert 1 <= len(probabilities) <= 4 and probabilities == sorted(probabilities, reverse=True)
    assert 0.0 < sum(probabilities) <= 1.0 + 1e-9
    seen = trip[: len(trip) * 2 // 3]
    assert route_match(world.network.length_m, seen, np.asarray(body["matched"]["segments"])) > 0.9
    assert body["matched"]["current_segment"] is not None
    # The best single guess is a point of the map.
    guess = body["best_guess"]
    network_lon, network_lat = world.network.geometry_lonlat[:, 0], world.network.geometry_lonlat[:, 1]
    assert network_lon.min() <= guess[0] <= network_lon.max() and network_lat.min() <= guess[1] <= network_lat.max()


def test_an_unknown_user_is_served_everyones_weights_with_a_marker(world, client):
    """A user_id the database has never seen (a typo?) is answered, with ``weights.fallback`` saying so; the
    trained user is served their own weights with no marker."""
    _, origin, destination = od(world)
    trip = world.fresh_trips[2]
    points = world.timed_points(trip[: len(trip) * 2 // 3])
    answers = {}
    for user in (world.user, "nobody-of-that-name"):
        route = client.get(
            "/v1/routes", params={"origin": origin, "destination": destination, "user_id": user},
            headers=world.headers(),
        )  # fmt: skip
        predicted = client.post(
            "/v1/destinations/predict", json={"user_id": user, "points": points}, headers=world.headers()
        )
        assert (route.status_code, predicted.status_code) == (200, 200), (route.text, predicted.text)
        assert route.json()["weights"] == predicted.json()["weights"]
        answers[user] = route.json()["weights"]
    assert answers[world.user]["scope"] == "user" and answers[world.user]["fallback"] is None
    unknown = answers["nobody-of-that-name"]
    assert unknown["scope"] in ("group", "population") and unknown["fallback"] == "unknown_user"


def test_a_live_trip_converges_to_its_true_destination_and_is_kept(world, client):
    trip = world.fresh_trips[0]
    points = world.timed_points(trip)
    trip_id = world.start_trip(client, world.client_key)
    goal = world.network.geometry(int(trip[-1]))[-1]
    tops = []
    for response in world.post_each_point(client, trip_id, points, world.client_key):
        assert response.status_code == 200, response.text
        top = response.json()["destinations"]
        assert (response.json()["best_guess"] is None) == (not top)
        if top:
            tops.append(
                float(np.hypot(*(np.radians(np.subtract(top[0]["location"], goal)) * [np.cos(np.radians(goal[1])), 1])))
                * 6.371e6
            )
    # Converges: at the end the most likely place is at the true destination; earlier it was farther.
    assert tops[-1] < 300.0, tops[-5:]
    assert np.median(tops[: len(tops) // 3]) > tops[-1]
    # A retried point is ignored, the state is unchanged.
    lon, lat, t = points[0]
    retry = client.post(
        f"/v1/trips/{trip_id}/points", json={"points": [{"seq": 0, "lon": lon, "lat": lat, "t": t}]},
        headers=world.headers(world.client_key),
    ).json()  # fmt: skip
    assert retry["accepted"] == 0 and retry["ignored"] == 1 and retry["points"] == len(points)
    ended = client.post(f"/v1/trips/{trip_id}/end", json={"keep": True}, headers=world.headers(world.client_key))
    assert ended.status_code == 200 and ended.json()["status"] == "ended"
    stored_id = ended.json()["stored_trip_id"]
    with world.factory() as session:
        stored = session.get(Trip, stored_id)
        assert stored.source == "live"
        assert route_match(world.network.length_m, trip, np.asarray(stored.segment_path)) > 0.95
        # The answer shows what was stored: the whole trip's match, and the stored trip itself.
        assert ended.json()["matched"]["segments"] == stored.segment_path
        assert ended.json()["matched"]["current_segment"] == stored.segment_path[-1]
        assert ended.json()["stored_trip"]["trip_id"] == stored_id
        assert ended.json()["stored_trip"]["points"] == len(points) and ended.json()["stored_trip"]["source"] == "live"
        stored_length = float(world.network.length_m[stored.segment_path].sum())
        assert ended.json()["stored_trip"]["distance_m"] == round(stored_length, 1)
    # Asked again, the ended trip answers the same.
    again = client.get(f"/v1/trips/{trip_id}", headers=world.headers(world.client_key))
    assert (
        again.json()["matched"] == ended.json()["matched"]
        and again.json()["stored_trip"] == ended.json()["stored_trip"]
    )
    late = client.post(
        f"/v1/trips/{trip_id}/points", json={"points": [{"seq": 999, "lon": lon, "lat": lat, "t": t + 1e4}]},
        headers=world.headers(world.client_key),
    )  # fmt: skip
    assert late.status_code == 409 and late.json()["code"] == "TripEnded"


def test_bad_live_points_are_refused_and_nothing_is_stored(world, client):
    trip_id = world.start_trip(client)
    lon, lat, t = world.timed_points(world.fresh_trips[1])[0]
    good = {"seq": 5, "lon": lon, "lat": lat, "t": t}
    assert (
        client.post(f"/v1/trips/{trip_id}/points", json={"points": [good]}, headers=world.headers()).status_code == 200
    )
    earlier = {"seq": 6, "lon": lon, "lat": lat, "t": t - 10}  # later seq, earlier time
    response = client.post(
        f"/v1/trips/{trip_id}/points", json={"points": [{**good, "seq": 7, "t": t + 5}, earlier]},
        headers=world.headers(),
    )  # fmt: skip
    assert response.status_code == 400 and response.json()["code"] == "InvalidValue"
    assert "seq 6" in response.json()["detail"]
    for bad, field in (({**good, "lat": 95.0}, "lat"), ({**good, "lon": "nan"}, "lon"), ({**good, "seq": -1}, "seq")):
        response = client.post(f"/v1/trips/{trip_id}/points", json={"points": [bad]}, headers=world.headers())
        assert response.status_code == 400, response.text
        assert response.headers["content-type"].startswith("application/problem+json")
        assert any(field in e["field"] for e in response.json()["errors"])
    with world.factory() as session:
        assert session.scalar(select(func.count()).select_from(LivePoint).where(LivePoint.trip_id == trip_id)) == 1
    missing = client.get("/v1/trips/no-such-trip", headers=world.headers())
    assert missing.status_code == 404 and missing.json()["code"] == "NotFound"


def test_map_matching_as_a_service(world, client):
    trip = world.fresh_trips[1]
    points = world.timed_points(trip, spacing_s=3.0)
    response = client.post("/v1/match", json={"points": points}, headers=world.headers(world.open_key))
    assert response.status_code == 200, response.text
    body = response.json()
    assert route_match(world.network.length_m, trip, np.asarray(body["segments"])) > 0.95
    assert body["matched_share"] > 0.95 and len(body["points"]) == len(points)
    assert all(p is None or p["distance_m"] < 5.0 for p in body["points"])


def test_match_returns_every_piece_and_why_the_trace_broke(world, client):
    """A trip driven twice, the second time starting 1 s after the first ends (a jump from its end back to
    its start that no car makes): both pieces come back, each with its points, and the break between them is
    named; ``segments`` is the longer piece."""
    first = second = world.fresh_trips[1]
    a = world.timed_points(first, spacing_s=3.0)
    b = world.timed_points(second, start=a[-1][2] + 1.0, spacing_s=4.0)
    jump = float(np.hypot(a[-1][0] - b[0][0], a[-1][1] - b[0][1]) * 111_000)  # metres, roughly
    assert jump > 500.0, "the trip must end far from its start for a 1 s jump to be impossible"
    response = client.post("/v1/match", json={"points": a + b}, headers=world.headers(world.open_key))
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["breaks"] == 1 and len(body["pieces"]) == 2
    (gap,) = body["break_points"]
    assert gap["reason"] == "too_fast" and gap["before_point"] == len(a)
    one, two = body["pieces"]
    assert one["last_point"] == gap["after_point"] and two["first_point"] == gap["before_point"]
    assert route_match(world.network.length_m, first, np.asarray(one["segments"])) > 0.95
    assert route_match(world.network.length_m, second, np.asarray(two["segments"])) > 0.95
    longer = max(body["pieces"], key=lambda p: p["last_point"] - p["first_point"])
    assert body["segments"] == longer["segments"]
    assert all(p["geometry"]["type"] == "LineString" and p["distance_m"] > 0 for p in body["pieces"])
    # A live trip streaming the same points says where it broke, and follows the piece since the break.
    trip_id = world.start_trip(client)
    streamed = [{"seq": i, "lon": x, "lat": y, "t": t} for i, (x, y, t) in enumerate(a + b)]
    live = client.post(f"/v1/trips/{trip_id}/points", json={"points": streamed}, headers=world.headers())
    assert live.status_code == 200, live.text
    matched = live.json()["matched"]
    assert [(g["before_point"], g["reason"]) for g in matched["breaks"]] == [(len(a), "too_fast")]
    assert route_match(world.network.length_m, second, np.asarray(matched["segments"])) > 0.95


def long_drive(network, n_points: int, rng) -> np.ndarray:
    """(n, 3) a 1 Hz GPS trace of one long drive: routes chained end to start until it has ``n_points``."""
    planner = RoutePlanner(network, travel_time_s(network)[network.turn_targets])
    path = [int(rng.integers(network.n_segments))]
    seconds = travel_time_s(network)
    while seconds[path].sum() < 1.2 * n_points:  # render_gps drives at 60–100 % of free flow
        goal = int(rng.integers(network.n_segments))
        if goal != path[-1]:
            path.extend(int(s) for s in planner.route(path[-1], goal).segments[1:])
    points = render_gps(network, np.array(path), rng, sigma_m=5.0, interval_s=1.0)
    return points[:n_points]


def test_match_takes_a_100000_point_trace_and_answers_as_the_batch_match(world, client):
    from models.matching.hmm import MapMatcher
    from models.matching.trace import Trace

    points = long_drive(world.network, 100_000, np.random.default_rng(15))
    assert points.shape[0] == 100_000
    response = client.post("/v1/match", json={"points": points.tolist()}, headers=world.headers(world.open_key))
    assert response.status_code == 200, response.text[:300]
    body = response.json()
    expected = MapMatcher(world.network).match(Trace("long", points))
    assert [p["segments"] for p in body["pieces"]] == [piece.segments.tolist() for piece in expected.pieces]
    served = [-1 if p is None else p["segment_id"] for p in body["points"]]
    assert served == expected.point_segment.tolist()
    assert body["breaks"] == expected.breaks and len(body["points"]) == 100_000
    too_many = {"points": points.tolist() + points[-1:].tolist() * 100_001}
    refused = client.post("/v1/match", json=too_many, headers=world.headers(world.open_key))
    assert refused.status_code in (400, 413)


def test_bad_requests_name_the_field(world, client):
    _, origin, destination = od(world)
    cases = [
        ({"origin": "1,2,3", "destination": destination, "user_id": "u"}, "origin", "InvalidValue"),
        ({"origin": origin, "destination": "-8.6,95", "user_id": "u"}, "destination", "InvalidValue"),
        ({"origin": "0,0", "destination": destination, "user_id": "u"}, "origin", "NoSegment"),
        ({"origin": origin, "destination": destination, "user_id": "u", "alternatives": 9}, "alternatives", None),
        ({"origin": origin, "destination": destination, "user_id": "u", "network": "atlantis"}, None, "NotFound"),
    ]
    for params, field, code in cases:
        response = client.get("/v1/routes", params=params, headers=world.headers())
        assert response.status_code in (400, 404), (params, response.text)
        body = response.json()
        if code:
            assert body["code"] == code, body
        if field:
            assert field in body["detail"], body
    many = [[-8.6, 41.1, float(i)] for i in range(10_001)]
    response = client.post("/v1/destinations/predict", json={"user_id": "u", "points": many}, headers=world.headers())
    assert response.status_code == 400 and "points" in response.json()["detail"]


def test_authentication_and_authorisation(world, client):
    _, origin, destination = od(world)
    params = {"origin": origin, "destination": destination, "user_id": world.user}
    none = client.get("/v1/routes", params=params)
    assert none.status_code == 401 and none.json()["code"] == "Unauthorized"
    assert none.headers["www-authenticate"] == "Bearer"
    assert client.get("/v1/routes", params=params, headers={"Authorization": "Bearer pk_wrong"}).status_code == 401
    assert client.get("/v1/routes", params=params, headers={"Authorization": "Basic abc"}).status_code == 401
    other = client.get(
        "/v1/routes", params={**params, "user_id": "someone-else"}, headers=world.headers(world.client_key)
    )
    assert other.status_code == 403 and other.json()["code"] == "Forbidden"
    assert client.get("/v1/admin/weights", headers=world.headers(world.client_key)).status_code == 403
    assert client.get("/v1/admin/weights", headers=world.headers(world.open_key)).status_code == 403
    assert client.get("/v1/admin/weights", headers=world.headers()).status_code == 200
    trip_id = world.start_trip(client)
    stranger_key_view = client.get(f"/v1/trips/{trip_id}", headers=world.headers(world.client_key))
    assert stranger_key_view.status_code == 200  # the trip is this key's user's
    assert client.get("/healthz").status_code == 200


def test_retraining_activates_new_weights_that_are_served_at_once_and_rollback(world, client):
    _, origin, destination = od(world)
    params = {"origin": origin, "destination": destination, "user_id": world.user}

    def served():
        return client.get("/v1/routes", params=params, headers=world.headers()).json()["weights"]["id"]

    before = served()
    response = client.post("/v1/admin/retrain", json={"scope": "all"}, headers=world.headers())
    assert response.status_code == 202, response.text
    job_id = response.json()["job_id"]
    assert response.headers["location"] == f"/v1/admin/jobs/{job_id}"  # where to poll
    busy = client.post("/v1/admin/retrain", json={"scope": "all"}, headers=world.headers())
    assert busy.status_code == 409 and busy.json()["code"] == "Conflict"
    assert run_worker(world.factory, data_dir=world.data_dir, once=True, say=lambda m: None) == 1
    job = client.get(f"/v1/admin/jobs/{job_id}", headers=world.headers()).json()
    assert job["status"] == "succeeded" and job["progress"] == 1.0
    after = served()
    assert after > before  # picked up without a restart
    assert client.post(f"/v1/admin/weights/{before}/activate", headers=world.headers()).status_code == 200
    assert served() == before
    listed = client.get("/v1/admin/weights", headers=world.headers()).json()
    assert {w["id"] for w in listed if w["active"]} >= {before}
    assert client.post("/v1/admin/weights/999999/activate", headers=world.headers()).status_code == 404
    bad = client.post("/v1/admin/retrain", json={"scope": "users"}, headers=world.headers())
    assert bad.status_code == 400


def test_metrics_and_readiness(world, client):
    assert client.get("/readyz").json()["status"] == "ready"
    text = client.get("/metrics").text
    assert 'procab_request_seconds_bucket{le="0.01",method="GET",route="/v1/routes"' in text
    assert "procab_cache_lookups_total" in text and "procab_solve_seconds" in text
    # Server-side stages: every SQL statement, the key lookup, and a live update's parts.
    assert 'procab_stage_seconds_count{stage="db"}' in text and 'procab_stage_seconds_count{stage="auth"}' in text
    assert 'procab_solve_seconds_count{kind="match"}' in text and 'procab_solve_seconds_count{kind="eta"}' in text
    assert f'procab_process{{pid="{os.getpid()}"}} 1.0' in text
    # A request that fails in a handler is timed with its status too.
    assert client.get("/v1/trips/no-such-trip", headers=world.headers()).status_code == 404
    text = client.get("/metrics").text
    assert 'route="/v1/trips/{trip_id}",status="404"' in text


def test_live_trips_are_not_in_memory_only(world):
    """Another API process (a fresh app: empty caches) continues a trip that this one started."""

    trip = world.fresh_trips[2]
    points = world.timed_points(trip)
    half = len(points) // 2
    with TestClient(create_app(world.settings())) as first:
        trip_id = world.start_trip(first)
        payload = [{"seq": i, "lon": p[0], "lat": p[1], "t": p[2]} for i, p in enumerate(points[:half])]
        first.post(f"/v1/trips/{trip_id}/points", json={"points": payload}, headers=world.headers())
    with TestClient(create_app(world.settings())) as second:
        payload = [{"seq": i, "lon": p[0], "lat": p[1], "t": p[2]} for i, p in enumerate(points) if i >= half]
        response = second.post(f"/v1/trips/{trip_id}/points", json={"points": payload}, headers=world.headers())
        assert response.status_code == 200 and response.json()["points"] == len(points)
        continued = response.json()
    with TestClient(create_app(world.settings())) as third:  # the same answer from scratch
        again = third.get(f"/v1/trips/{trip_id}", headers=world.headers()).json()
    assert continued["matched"] == again["matched"]
    assert [d["segment_id"] for d in continued["destinations"]] == [d["segment_id"] for d in again["destinations"]]
    with world.factory() as session:
        assert session.get(LiveTrip, trip_id).status == "active"


def test_two_servers_taking_turns_on_one_live_trip_answer_as_one_server(world):
    """Two API processes (each with its own caches) behind a client that alternates between them,
    one point per request — each must notice the points the other stored (its cached points are checked
    against the database's count) — answer at the end as a server that saw every point; a point that
    arrives out of order (a lower seq, later) is matched in its place, not after the others."""

    trip = world.fresh_trips[1]
    points = world.timed_points(trip)
    order = list(range(len(points)))
    order[-3], order[-2] = order[-2], order[-3]  # the second-to-last point is sent after the last one
    with TestClient(create_app(world.settings())) as a, TestClient(create_app(world.settings())) as b:
        trip_id = world.start_trip(a)
        for turn, i in enumerate(order):
            server = (a, b)[turn % 2]
            point = {"seq": i, "lon": points[i][0], "lat": points[i][1], "t": points[i][2]}
            response = server.post(f"/v1/trips/{trip_id}/points", json={"points": [point]}, headers=world.headers())
            assert response.status_code == 200, response.text
            assert response.json()["points"] == turn + 1
        last = response.json()
        from_a = a.get(f"/v1/trips/{trip_id}", headers=world.headers()).json()
    with TestClient(create_app(world.settings())) as fresh:
        again = fresh.get(f"/v1/trips/{trip_id}", headers=world.headers()).json()
    for answer in (last, from_a):
        assert answer["matched"] == again["matched"]
        assert [d["segment_id"] for d in answer["destinations"]] == [d["segment_id"] for d in again["destinations"]]
        assert answer["destinations"] == again["destinations"]
        assert answer["best_guess"] == again["best_guess"] and answer["route"] == again["route"]


def test_a_key_revoked_elsewhere_is_refused_at_the_next_request_of_a_server_that_had_it_cached(world):
    """Servers keep key lookups per serving generation; a revocation by another process (here the
    CLI's query, in its own transaction) raises it, so the key fails at once, not after a cache's lifetime."""

    from app.auth import new_key
    from app.db import queries
    from app.db.engine import transaction

    with transaction(world.factory) as session:
        key, key_id = new_key(session, role="client")
    with TestClient(create_app(world.settings())) as server:
        for _ in range(2):  # the second is answered from the cache
            assert server.get("/v1/networks", headers=world.headers(key)).status_code == 200
        with transaction(world.factory) as session:
            queries.revoke_api_key(session, key_id=key_id)
        refused = server.get("/v1/networks", headers=world.headers(key))
        assert refused.status_code == 401, refused.text
        assert server.get("/v1/networks", headers=world.headers()).status_code == 200  # other keys still work


def test_without_a_worker_the_api_runs_retraining_in_a_background_process(world):
    import time

    from app.jobs.background import stop_worker

    with TestClient(create_app(world.settings(embedded_worker=True))) as embedded:
        job_id = embedded.post("/v1/admin/retrain", json={"scope": "all"}, headers=world.headers()).json()["job_id"]
        deadline = time.monotonic() + 180
        while True:
            job = embedded.get(f"/v1/admin/jobs/{job_id}", headers=world.headers()).json()
            if job["status"] in ("succeeded", "failed"):
                break
            assert time.monotonic() < deadline, job
            time.sleep(0.5)
        stop_worker()
    assert job["status"] == "succeeded", job["error"]
    assert job["result"]["weights"] == 7


def test_retrain_without_a_body_means_everything(world, client):
    response = client.post("/v1/admin/retrain", headers=world.headers())
    assert response.status_code == 202, response.text
    assert run_worker(world.factory, data_dir=world.data_dir, once=True, say=lambda m: None) == 1
    job = client.get(f"/v1/admin/jobs/{response.json()['job_id']}", headers=world.headers()).json()
    assert job["status"] == "succeeded" and job["scope"] == "all"


def test_only_weights_inside_the_convergence_margin_are_served(world, client):
    # Every row training wrote certifies ρ(A) ≤ MARGIN; a row without that (e.g. written before the margin
    # existed) whose weights are too close to divergence is refused by name, never factorised and served.
    from app.db import queries
    from app.db.engine import transaction
    from app.db.tables import Network, Weights

    with transaction(world.factory) as session:
        rows = session.scalars(select(Weights).where(Weights.network_id == world.network_id)).all()
        assert rows and all(row.metrics["spectral_radius_bound"] <= MARGIN for row in rows)
        network = session.get(Network, world.network_id)
        cheap = world.graph.theta_from({"constant": 0.0, "length_km": -0.1})  # ρ(A) > 1: Z diverges
        queries.store_and_activate(
            session, network=network, job_id=None, feature_names=world.graph.feature_names,
            feature_set_version=FEATURE_SET_VERSION, weights=[queries.NewWeights("user", "wanderer", list(cheap), {})],
        )  # fmt: skip
    assert spectral_radius_bound(world.network, world.graph.rewards(cheap)) > 1.0
    _, origin, destination = od(world)
    response = client.get(
        "/v1/routes", params={"origin": origin, "destination": destination, "user_id": "wanderer"},
        headers=world.headers(),
    )  # fmt: skip
    assert response.status_code == 503, response.text
    assert response.json()["code"] == "InvalidWeights" and "spectral radius" in response.json()["detail"]


def test_personalised_routes_use_the_weights_and_their_per_segment_residuals(world, client):
    from app.db import queries
    from app.db.tables import Weights
    from models.network.planning import RoutePlanner

    for k in range(len(world.fresh_trips)):
        _, origin, destination = od(world, k)
        body = client.get(
            "/v1/routes", params={"origin": origin, "destination": destination, "user_id": world.user},
            headers=world.headers(),
        ).json()  # fmt: skip
        with world.factory() as session:
            row = session.get(Weights, body["weights"]["id"])
            residuals = queries.segment_rewards_of(session, row)
            assert residuals is not None and np.any(residuals != 0.0)
            graph = world.graph.with_segment_rewards(residuals)
            cost = -graph.rewards(np.asarray(row.theta))
        first, last = body["waypoints"][0]["segment_id"], body["waypoints"][1]["segment_id"]
        expected = RoutePlanner(world.network, cost, landmarks=0).route(first, last).segments
        assert body["routes"][0]["segments"] == [int(s) for s in expected]


def test_identical_concurrent_retries_store_each_point_once_and_all_succeed(world, client):
    """16 identical requests at once, for each of 100 points: every answer is 200 and each (trip, seq) is one
    row."""
    from concurrent.futures import ThreadPoolExecutor

    trip_id = world.start_trip(client)
    line = world.timed_points(world.fresh_trips[2])
    points = [(line[i % len(line)][0], line[i % len(line)][1], line[0][2] + 5.0 * i) for i in range(100)]

    def send(seq: int) -> int:
        lon, lat, t = points[seq]
        body = {"points": [{"seq": seq, "lon": lon, "lat": lat, "t": t}]}
        return client.post(f"/v1/trips/{trip_id}/points", json=body, headers=world.headers()).status_code

    with ThreadPoolExecutor(16) as pool:
        for seq in range(len(points)):
            statuses = list(pool.map(send, [seq] * 16))
            assert statuses == [200] * 16, statuses
    with world.factory() as session:
        rows = session.execute(
            select(LivePoint.seq, func.count()).where(LivePoint.trip_id == trip_id).group_by(LivePoint.seq)
        )
        assert dict(rows.all()) == {seq: 1 for seq in range(len(points))}


def test_a_repeated_seq_with_other_coordinates_is_a_conflict_and_stores_nothing(world, client):
    trip_id = world.start_trip(client)
    (lon, lat, t), (lon2, lat2, t2) = world.timed_points(world.fresh_trips[1])[:2]
    first = {"seq": 0, "lon": lon, "lat": lat, "t": t}
    assert (
        client.post(f"/v1/trips/{trip_id}/points", json={"points": [first]}, headers=world.headers()).status_code == 200
    )
    moved = {**first, "lon": lon + 0.001}
    fresh = {"seq": 1, "lon": lon2, "lat": lat2, "t": t2}
    response = client.post(f"/v1/trips/{trip_id}/points", json={"points": [fresh, moved]}, headers=world.headers())
    assert response.status_code == 409 and response.json()["code"] == "PointConflict"
    assert "seq 0" in response.json()["detail"]
    twice = client.post(
        f"/v1/trips/{trip_id}/points", json={"points": [fresh, {**fresh, "lat": lat2 + 0.001}]}, headers=world.headers()
    )
    assert twice.status_code == 409 and "seq 1" in twice.json()["detail"]
    with world.factory() as session:  # seq 1 was in both refused requests: not stored
        assert session.scalars(select(LivePoint.seq).where(LivePoint.trip_id == trip_id)).all() == [0]


def _decimals(value: float) -> int:
    text = repr(float(value))
    return 0 if "e" in text or "." not in text else len(text.split(".")[1].rstrip("0"))


@pytest.mark.parametrize("profile", ["personalized", "fastest", "shortest"])
def test_the_profiles_best_route_comes_first_with_rounded_numbers_and_waypoints_on_it(world, client, profile):
    """With alternatives, the fastest route is first for profile=fastest (not the most probable),
    the shortest for shortest; metres and seconds to 0.1, coordinates to 6 decimals, waypoints where the
    geometry starts and ends."""
    _, origin, destination = od(world, 1)
    body = client.get(
        "/v1/routes",
        params={"origin": origin, "destination": destination, "user_id": world.user, "alternatives": 4,
                "profile": profile},
        headers=world.headers(),
    ).json()  # fmt: skip
    routes = body["routes"]
    assert len(routes) >= 2, "the synthetic city has alternatives between these ends"
    key = {"personalized": lambda r: -r["probability"], "fastest": lambda r: r["duration_s"],
           "shortest": lambda r: r["distance_m"]}[profile]  # fmt: skip
    assert key(routes[0]) <= min(key(r) for r in routes) + 0.05
    for route in routes:
        assert _decimals(route["distance_m"]) <= 1 and _decimals(route["duration_s"]) <= 1
        assert 0.0 < route["probability"] <= 1.0 and float(f"{route['probability']:.6g}") == route["probability"]
        line = route["geometry"]["coordinates"]
        assert all(_decimals(v) <= 6 for point in line for v in point)
        assert line[0] == list(body["waypoints"][0]["location"]) and line[-1] == list(body["waypoints"][1]["location"])
    for waypoint in body["waypoints"]:
        assert all(_decimals(v) <= 6 for v in waypoint["location"]) and _decimals(waypoint["distance_m"]) <= 1


def test_fastest_and_shortest_routes_need_no_training(world, client, tmp_path):
    """A network registered but never trained serves fastest and shortest routes (no probabilities, no
    weights), while the personalised profile says what is missing."""
    from app.catalog import register_current_network
    from app.db.engine import transaction
    from app.db.tables import Network
    from app.io.artifacts import save_network

    save_network(world.data_dir, "untrained", world.network)
    with transaction(world.factory) as session:
        register_current_network(session, world.data_dir, "untrained")
    _, origin, destination = od(world, 2)
    query = {"origin": origin, "destination": destination, "user_id": world.user, "network": "untrained"}
    try:
        for profile in ("fastest", "shortest"):
            response = client.get("/v1/routes", params={**query, "profile": profile, "alternatives": 2},
                                  headers=world.headers())  # fmt: skip
            assert response.status_code == 200, response.text
            body = response.json()
            assert body["weights"] is None and body["durations"]["source"] == "posted"
            assert all(r["probability"] is None for r in body["routes"]) and body["routes"][0]["distance_m"] > 0
        response = client.get("/v1/routes", params=query, headers=world.headers())
        assert response.status_code == 404 and "procab train" in response.json()["detail"]
    finally:  # the other tests of this module serve one network
        with transaction(world.factory) as session:
            session.query(Network).filter(Network.name == "untrained").delete()


def test_jobs_are_listed_newest_first_with_paging(world, client):
    from app.db import queries
    from app.db.engine import transaction

    with transaction(world.factory) as session:
        for _ in range(3):
            queries.enqueue_job(session, network_id=world.network_id, scope="all", parameters={}).status = "failed"
    first = client.get("/v1/admin/jobs", params={"limit": 2}, headers=world.headers()).json()
    assert len(first["jobs"]) == 2 and first["next_offset"] == 2
    ids = [job["id"] for job in first["jobs"]]
    assert ids == sorted(ids, reverse=True)
    rest = client.get("/v1/admin/jobs", params={"limit": 2, "offset": 2}, headers=world.headers()).json()
    assert not set(ids) & {job["id"] for job in rest["jobs"]}
    failed = client.get("/v1/admin/jobs", params={"status": "failed", "limit": 500}, headers=world.headers()).json()
    assert len(failed["jobs"]) >= 3 and all(job["status"] == "failed" for job in failed["jobs"])
    assert all(_decimals(job["progress"]) <= 3 for job in failed["jobs"] + first["jobs"])
    assert client.get("/v1/admin/jobs", headers=world.headers(world.client_key)).status_code == 403
    assert client.get("/v1/admin/jobs", params={"status": "nope"}, headers=world.headers()).status_code in (400, 422)


def test_the_map_page_and_the_docs_are_served_with_local_assets_only(client):
    page = client.get("/map")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert client.get("/", follow_redirects=False).headers["location"] == "/map"
    docs = client.get("/docs").text
    for html in (page.text, docs):
        assert "https://" not in html.replace("https://www.openstreetmap.org", ""), "nothing from a CDN"
    for asset in (
        "/static/vendor/leaflet/leaflet.js",
        "/static/map.js",
        "/static/vendor/swagger-ui/swagger-ui-bundle.js",
    ):
        assert asset in page.text + docs and client.get(asset).status_code == 200


def test_networks_and_their_segments_for_drawing(world, client):
    networks = client.get("/v1/networks", headers=world.headers(world.client_key)).json()["networks"]
    town = next(n for n in networks if n["name"] == "town")
    assert town["segments"] == world.network.n_segments and town["trained"]
    points = world.network.geometry_lonlat
    expected = [points[:, 0].min(), points[:, 1].min(), points[:, 0].max(), points[:, 1].max()]
    assert np.allclose(town["bbox"], expected, atol=1e-6)
    geojson = client.get("/v1/networks/town/segments", headers=world.headers())
    features = geojson.json()["features"]
    assert len(features) == world.network.n_segments
    s = 17
    assert features[s]["properties"]["segment_id"] == s
    assert np.allclose(features[s]["geometry"]["coordinates"], world.network.geometry(s), atol=1e-6)
    encoded = client.get("/v1/networks/town/segments", params={"geometry": "polyline6"}, headers=world.headers()).json()
    decoded = polyline.decode(encoded["features"][s]["geometry"], 6)
    assert np.allclose([(lon, lat) for lat, lon in decoded], world.network.geometry(s), atol=1e-6)
    again = client.get(
        "/v1/networks/town/segments", headers={**world.headers(), "If-None-Match": geojson.headers["etag"]}
    )
    assert again.status_code == 304
    assert client.get("/v1/networks/nowhere/segments", headers=world.headers()).status_code == 404
    assert client.get("/v1/networks/town/segments").status_code == 401


def test_users_their_stored_trips_and_their_weights_in_words(world, client):
    everyone = client.get("/v1/users", params={"limit": 2}, headers=world.headers()).json()
    assert len(everyone["users"]) == 2 and everyone["next_offset"] == 2
    own = client.get("/v1/users", headers=world.headers(world.client_key)).json()["users"]
    assert [u["user_id"] for u in own] == [world.user] and own[0]["trips"] > 0
    trips = client.get(f"/v1/users/{world.user}/trips", headers=world.headers(world.client_key)).json()["trips"]
    assert len(trips) == own[0]["trips"] and all(t["network"] == "town" for t in trips)
    detail = client.get(f"/v1/users/{world.user}/trips/{trips[0]['trip_id']}", headers=world.headers()).json()
    assert detail["segments"] and detail["geometry"]["type"] == "LineString"
    other = str(world.drivers[1].user)
    assert client.get(f"/v1/users/{other}/trips", headers=world.headers(world.client_key)).status_code == 403
    assert client.get(f"/v1/users/{world.user}/trips/999999", headers=world.headers()).status_code == 404
    weights = client.get(f"/v1/users/{world.user}/weights", headers=world.headers(world.client_key)).json()
    assert weights["weights"]["scope"] == "user"
    features = {f["feature"]: f for f in weights["features"]}
    per_minute = features["time_min"]["theta"]
    assert per_minute < 0 and features["time_min"]["seconds"] == 60.0
    for f in features.values():
        if f["feature"] == "time_min" or f["seconds"] is None or abs(f["seconds"]) < 0.5:
            continue
        # A weight of the same sign as time's is a cost: avoided, worth that many seconds of driving.
        assert (f["seconds"] > 0) == (f["theta"] * per_minute > 0)
        assert f["words"].startswith("avoids" if f["seconds"] > 0 else "prefers")
        assert abs(f["seconds"] - 60.0 * f["theta"] / per_minute) < 0.1 + 1e-3 * abs(f["seconds"])
    assert "left turns" in features["turn_left"]["words"]


def test_a_training_with_latent_types_serves_each_users_type_posterior(world, client):
    """``types`` in a training stores one weights row per type (scope "type") and every user's
    posterior in the job's result; ``GET /v1/users/{id}/type`` recomputes a user's posterior from their
    stored trips against the active types."""
    from app.jobs.executors import LocalExecutor
    from app.jobs.training import TrainingParameters
    from app.jobs.worker import train_now

    before = client.get(f"/v1/users/{world.user}/type", headers=world.headers())
    assert before.status_code == 404 and "--types" in before.json()["detail"]
    parameters = TrainingParameters(strengths=(4.0, 32.0), max_iter=40, types=2, residuals=False)
    _, result = train_now(
        world.factory, data_dir=world.data_dir, network_id=world.network_id, parameters=parameters,
        executor=LocalExecutor(1),
    )  # fmt: skip
    types = result["types"]  # 2 asked; a type no driver holds is dropped (4 drivers, 2 planted groups close by)
    k = types["k"]
    assert k in (1, 2) and len(types["mixing"]) == k and sum(types["mixing"].values()) == pytest.approx(1.0, abs=1e-5)
    assert set(types["posterior"]) == {str(d.user) for d in world.drivers}
    assert all(len(p) == k and sum(p) == pytest.approx(1.0, abs=1e-5) for p in types["posterior"].values())
    body = client.get(f"/v1/users/{world.user}/type", headers=world.headers(world.client_key)).json()
    probabilities = [t["probability"] for t in body["types"]]
    assert [t["type"] for t in body["types"]] == [f"t{i}" for i in range(k)] and body["trips"] > 0
    assert sum(probabilities) == pytest.approx(1.0, abs=1e-5)
    assert body["most_probable"] == body["types"][int(np.argmax(probabilities))]["type"]
    # The same posterior as the training's, up to the trips held out of it (here: the same argmax).
    assert body["most_probable"] == f"t{int(np.argmax(types['posterior'][world.user]))}"
    other = str(world.drivers[1].user)
    assert client.get(f"/v1/users/{other}/type", headers=world.headers(world.client_key)).status_code == 403
    newcomer = client.get("/v1/users/nobody-yet/type", headers=world.headers()).json()
    assert newcomer["trips"] == 0 and newcomer["most_probable"] is None
    assert [t["probability"] for t in newcomer["types"]] == pytest.approx([t["prior"] for t in newcomer["types"]])
    refused = client.post("/v1/admin/retrain", json={"scope": "users", "users": [world.user], "types": 2},
                          headers=world.headers())  # fmt: skip
    assert refused.status_code == 400 and refused.json()["errors"][0]["field"] == "types", refused.text
    # Every driver's own weights were shrunk toward their most probable type, and so is a users refit.
    from app.db import queries

    with world.factory() as session:
        active = queries.active_weights(session, network_id=world.network_id)
        for driver in world.drivers:
            row = active[("user", str(driver.user))]
            want = f"t{int(np.argmax(types['posterior'][str(driver.user)]))}"
            assert row.metrics["prior"] == f"type {want}", row.metrics
    train_now(
        world.factory, data_dir=world.data_dir, network_id=world.network_id, scope="users",
        parameters=TrainingParameters(users=[world.user]), executor=LocalExecutor(1),
    )  # fmt: skip
    with world.factory() as session:
        row = queries.active_weights(session, network_id=world.network_id)[("user", world.user)]
        # the same trips (the same held-out split) under the same types: the training's most probable type
        assert row.metrics["prior"] == f"type t{int(np.argmax(types['posterior'][world.user]))}", row.metrics


def test_retrain_with_attributes_names_what_is_wrong(world, client):
    """Attribute features are asked for by column; a column no user has, a users-scope request and
    an unknown road feature are 400s naming the field, and nothing is queued."""
    from app.db.tables import TrainingJob

    with world.factory() as session:
        before = session.query(TrainingJob).count()
    cases = [
        ({"attributes": ["height"]}, "attributes", "no user has the attribute height"),
        ({"attributes": ["a", "a"]}, "attributes", "named twice"),
        ({"scope": "users", "users": [world.user], "attributes": ["age"]}, "attributes", "full training"),
        ({"attribute_features": ["no_such_feature"]}, "attribute_features", "unknown features: no_such_feature"),
        ({"attribute_features": ["time_min"]}, "attribute_features", "need attributes"),
    ]
    for body, field, words in cases:
        response = client.post("/v1/admin/retrain", json=body, headers=world.headers())
        assert response.status_code == 400, (body, response.text)
        error = response.json()["errors"][0]
        assert error["field"] == field and words in response.json()["detail"], (body, response.text)
    with world.factory() as session:
        assert session.query(TrainingJob).count() == before
