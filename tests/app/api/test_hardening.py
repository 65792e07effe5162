"""Inputs that once gave 500s or leaked, answered with a clear 4xx on both backends."""

from __future__ import annotations

from datetime import timedelta

from sqlalchemy import func, select

from app.db.base import utc_now
from app.db.tables import LivePoint, LiveTrip, TrainingJob
from tests.app.api.test_api import od as _od


def test_ids_beyond_the_database_integer_range_are_a_400_naming_the_id(world, client):
    for path, method in (
        ("/v1/admin/weights/9223372036854775808/activate", client.post),
        ("/v1/admin/weights/2147483648/activate", client.post),
        ("/v1/admin/jobs/2147483648", client.get),
        ("/v1/admin/jobs/0", client.get),
    ):
        response = method(path, headers=world.headers())
        assert response.status_code == 400, (path, response.text)
        assert response.headers["content-type"].startswith("application/problem+json")
        assert response.json()["errors"][0]["field"] in ("weights_id", "job_id")
    assert client.get("/v1/admin/jobs/2147483647", headers=world.headers()).status_code == 404


def test_nul_characters_anywhere_are_a_400_and_store_nothing(world, client):
    with world.factory() as session:
        trips_before = session.scalar(select(func.count()).select_from(LiveTrip))
    for response in (
        client.post("/v1/trips", json={"user_id": "a\u0000b"}, headers=world.headers()),
        client.get("/v1/trips/%00", headers=world.headers()),
        client.get(
            "/v1/routes", params={"origin": "0,0", "destination": "0,0", "user_id": "a\x00b"}, headers=world.headers()
        ),
        client.post(
            "/v1/trips",
            content=b'{"user_id": "a\x00b"}',
            headers={**world.headers(), "content-type": "application/json"},
        ),
    ):
        assert response.status_code == 400, response.text
        assert "NUL" in response.json()["detail"]
    with world.factory() as session:
        assert session.scalar(select(func.count()).select_from(LiveTrip)) == trips_before


def test_bodies_over_the_limit_are_a_413_before_they_are_parsed(world):
    from fastapi.testclient import TestClient

    from app.api import create_app

    with TestClient(create_app(world.settings(max_body_bytes=4096))) as client:
        big = {"user_id": world.user, "points": [[-8.6, 41.1, float(i)] for i in range(400)]}
        response = client.post("/v1/destinations/predict", json=big, headers=world.headers())
        assert response.status_code == 413 and response.json()["code"] == "BodyTooLarge"

        def chunks():  # no Content-Length: refused as the stream passes the limit
            yield b'{"user_id": "u", "points": ['
            for i in range(1000):
                yield b"[-8.6, 41.1, %d]," % i
            yield b"[-8.6, 41.1, 1001]]}"

        streamed = client.post(
            "/v1/destinations/predict",
            content=chunks(),
            headers={**world.headers(), "content-type": "application/json"},
        )
        assert streamed.status_code == 413
        small = client.post("/v1/trips", json={"user_id": world.user}, headers=world.headers())
        assert small.status_code == 201


def test_a_body_that_is_not_json_is_a_415(world, client):
    response = client.post(
        "/v1/trips", content=b"user_id=someone", headers={**world.headers(), "content-type": "text/plain"}
    )
    assert response.status_code == 415 and response.json()["code"] == "UnsupportedMediaType"
    assert "text/plain" in response.json()["detail"]


def test_another_users_trip_is_answered_as_one_that_does_not_exist(world, client):
    other = str(world.drivers[1].user)
    trip_id = client.post("/v1/trips", json={"user_id": other}, headers=world.headers()).json()["trip_id"]
    theirs = client.get(f"/v1/trips/{trip_id}", headers=world.headers(world.client_key))
    missing = client.get("/v1/trips/no-such-trip", headers=world.headers(world.client_key))
    assert theirs.status_code == missing.status_code == 404
    assert other not in theirs.text
    lon, lat, t = world.timed_points(world.fresh_trips[0])[0]
    point = {"points": [{"seq": 0, "lon": lon, "lat": lat, "t": t}]}
    assert (
        client.post(f"/v1/trips/{trip_id}/points", json=point, headers=world.headers(world.client_key)).status_code
        == 404
    )
    with world.factory() as session:
        assert session.scalar(select(func.count()).select_from(LivePoint).where(LivePoint.trip_id == trip_id)) == 0


def test_retraining_unknown_users_is_a_400_naming_them(world, client):
    response = client.post(
        "/v1/admin/retrain", json={"scope": "users", "users": [world.user, "nobody", "no-one"]}, headers=world.headers()
    )
    assert response.status_code == 400 and response.json()["errors"][0]["field"] == "users"
    assert "nobody" in response.json()["detail"] and "no-one" in response.json()["detail"]
    with world.factory() as session:
        assert session.scalar(select(func.count()).select_from(TrainingJob).where(TrainingJob.status == "queued")) == 0


def test_a_job_whose_worker_died_is_requeued_for_good_and_run(world, client, monkeypatch):
    """A running job with a stale heartbeat (its worker was killed): retrain requeues it — kept although
    retrain itself answers 409 — with its progress reset, and starts a worker for it."""
    from app.api.routers import admin

    started = []
    monkeypatch.setattr(admin, "ensure_worker", lambda settings, url: started.append(url) or True)
    with world.factory() as session:
        job = TrainingJob(
            network_id=world.network_id, scope="all", status="running", parameters={}, attempts=1, progress=0.6,
            stage="users", worker="dead-worker", heartbeat_at=utc_now() - timedelta(minutes=5),
        )  # fmt: skip
        session.add(job)
        session.commit()
        job_id = job.id
    settings = client.app.state.procab.settings
    monkeypatch.setattr(settings, "embedded_worker", True)
    response = client.post("/v1/admin/retrain", json={"scope": "all"}, headers=world.headers())
    assert response.status_code == 409, response.text
    with world.factory() as session:
        job = session.get(TrainingJob, job_id)
        assert job.status == "queued" and job.progress == 0.0 and "requeued" in job.stage
        session.delete(job)
        session.commit()
    assert started  # a worker was started for the requeued job


def test_json_types_are_not_coerced(world, client):
    trip_id = world.start_trip(client)
    lon, lat, t = world.timed_points(world.fresh_trips[0])[0]
    for bad, field in (
        ({"seq": 0, "lon": lon, "lat": lat, "t": False}, "t"),
        ({"seq": True, "lon": lon, "lat": lat, "t": t}, "seq"),
        ({"seq": 0, "lon": str(lon), "lat": lat, "t": t}, "lon"),
    ):
        response = client.post(f"/v1/trips/{trip_id}/points", json={"points": [bad]}, headers=world.headers())
        assert response.status_code == 400, response.text
        assert any(field in e["field"] for e in response.json()["errors"])
    ended = client.post(f"/v1/trips/{trip_id}/end", json={"keep": 0}, headers=world.headers())
    assert ended.status_code == 400 and ended.json()["errors"][0]["field"] == "keep"
    with world.factory() as session:
        assert session.scalar(select(func.count()).select_from(LivePoint).where(LivePoint.trip_id == trip_id)) == 0


def test_a_wrong_method_is_a_405_that_says_which_are_allowed(world, client):
    response = client.delete("/v1/routes", headers=world.headers())
    assert response.status_code == 405 and "GET" in response.headers["allow"]


def test_a_body_that_trickles_past_the_deadline_is_a_408_and_the_app_never_sees_it():
    import asyncio

    from app.api.limits import RequestLimits

    reached = []

    async def app(scope, receive, send):  # pragma: no cover - must not be reached
        reached.append(scope)

    async def main():
        sent = []
        chunks = [b'{"user_id": ', b'"u"', b"}"]

        async def receive():
            if len(chunks) > 2:
                return {"type": "http.request", "body": chunks.pop(0), "more_body": True}
            await asyncio.sleep(10)  # the client stalls
            return {"type": "http.request", "body": b"}", "more_body": False}

        async def send(message):
            sent.append(message)

        scope = {
            "type": "http", "method": "POST", "path": "/v1/trips", "raw_path": b"/v1/trips", "query_string": b"",
            "headers": [(b"content-type", b"application/json")],
        }  # fmt: skip
        await RequestLimits(app, body_timeout_s=0.2)(scope, receive, send)
        return sent

    sent = asyncio.run(main())
    assert not reached
    assert sent[0]["type"] == "http.response.start" and sent[0]["status"] == 408
    assert b"RequestTimeout" in b"".join(m.get("body", b"") for m in sent[1:])


def test_deleting_a_user_removes_everything_about_them_and_they_are_no_longer_served(world, client):
    from app.auth import new_key
    from app.db.engine import transaction
    from app.db.tables import ActiveWeights, ApiKey, Trip, User, Weights

    victim = str(world.drivers[3].user)
    _, origin, destination = _od(world)
    params = {"origin": origin, "destination": destination, "user_id": victim}
    before = client.get("/v1/routes", params=params, headers=world.headers())
    assert before.json()["weights"]["scope"] == "user"  # their own weights served, and now cached
    with transaction(world.factory) as session:
        own_key, _ = new_key(session, role="client", user=victim)
        other_key, _ = new_key(session, role="client", user=world.user)
    trip_id = client.post("/v1/trips", json={"user_id": victim}, headers=world.headers(own_key)).json()["trip_id"]
    lon, lat, t = world.timed_points(world.fresh_trips[0])[0]
    point = {"points": [{"seq": 0, "lon": lon, "lat": lat, "t": t}]}
    client.post(f"/v1/trips/{trip_id}/points", json=point, headers=world.headers(own_key))
    with world.factory() as session:
        user_id = session.scalar(select(User.id).where(User.external_id == victim))
        trips = session.scalar(select(func.count()).select_from(Trip).where(Trip.user_id == user_id))
    assert trips > 0
    refused = client.delete(f"/v1/users/{victim}", headers=world.headers(other_key))
    assert refused.status_code == 403  # another user's key may not
    response = client.delete(f"/v1/users/{victim}", headers=world.headers(own_key))  # their own key may
    assert response.status_code == 200, response.text
    deleted = response.json()["deleted"]
    assert deleted["trips"] == trips and deleted["live_trips"] == 1 and deleted["live_points"] == 1
    assert deleted["weights"] >= 1 and deleted["api_keys"] == 1
    with world.factory() as session:
        assert session.scalar(select(User.id).where(User.external_id == victim)) is None
        assert session.scalar(select(func.count()).select_from(Trip).where(Trip.user_id == user_id)) == 0
        assert session.scalar(select(func.count()).select_from(LiveTrip).where(LiveTrip.id == trip_id)) == 0
        assert session.scalar(select(func.count()).select_from(LivePoint).where(LivePoint.trip_id == trip_id)) == 0
        assert (
            session.scalar(
                select(func.count()).select_from(Weights).where(Weights.scope == "user", Weights.scope_key == victim)
            )
            == 0
        )
        assert (
            session.scalar(select(func.count()).select_from(ActiveWeights).where(ActiveWeights.scope_key == victim))
            == 0
        )
        assert session.scalar(select(func.count()).select_from(ApiKey).where(ApiKey.user_id == user_id)) == 0
    after = client.get("/v1/routes", params=params, headers=world.headers())
    assert after.status_code == 200 and after.json()["weights"]["scope"] != "user"  # no longer their weights
    assert client.get(f"/v1/trips/{trip_id}", headers=world.headers()).status_code == 404
    assert client.get("/v1/routes", params=params, headers=world.headers(own_key)).status_code == 401  # key gone
    assert client.delete(f"/v1/users/{victim}", headers=world.headers()).status_code == 404


def test_old_raw_points_are_purged_and_the_matched_paths_stay(world):
    from datetime import timedelta

    from app.db import queries
    from app.db.engine import transaction
    from app.db.tables import Trip

    with transaction(world.factory) as session:
        trip = LiveTrip(id="purge-me", network_id=world.network_id, user_id=1, status="ended", ended_at=utc_now())
        session.add(trip)
        session.flush()
        session.add(LivePoint(trip_id="purge-me", seq=0, lon=0.0, lat=0.0, t=0.0))
    with transaction(world.factory) as session:
        assert queries.purge_raw_points(session, older_than=timedelta(days=1))["live_points"] == 0  # too young
    with transaction(world.factory) as session:
        purged = queries.purge_raw_points(session, older_than=timedelta(seconds=0))
    assert purged["live_points"] == 1 and purged["trips"] > 0
    with world.factory() as session:
        assert session.scalar(select(func.count()).select_from(LivePoint).where(LivePoint.trip_id == "purge-me")) == 0
        stored = session.scalars(select(Trip)).all()
        assert all(t.points == [] for t in stored) and all(len(t.segment_path) >= 1 for t in stored)


def test_a_key_over_its_request_rate_gets_a_429_with_retry_after_and_others_do_not(world):
    from fastapi.testclient import TestClient

    from app.api import create_app
    from app.api.limits import RateLimiter

    with TestClient(create_app(world.settings(rate_limit_per_s=0.5, rate_limit_burst=3))) as client:
        statuses = [client.get("/v1/admin/weights", headers=world.headers()).status_code for _ in range(4)]
        assert statuses == [200, 200, 200, 429]
        refused = client.get("/v1/admin/weights", headers=world.headers())
        assert refused.status_code == 429 and refused.json()["code"] == "TooManyRequests"
        assert 1 <= int(refused.headers["retry-after"]) <= 2
        assert client.get("/v1/trips/none", headers=world.headers(world.client_key)).status_code == 404  # own bucket
    bucket = RateLimiter(rate=2.0, burst=2.0)
    assert [bucket.take(1, now=0.0), bucket.take(1, now=0.0)] == [0.0, 0.0]
    assert bucket.take(1, now=0.0) == 0.5  # one token comes back in half a second
    assert bucket.take(1, now=0.5) == 0.0 and bucket.take(2, now=0.5) == 0.0


def test_route_geometry_never_repeats_a_point_once_rounded():
    """A projection a few centimetres from a vertex rounds to it: the line leaves the repeat out (as GeoJSON
    and as polyline6) and keeps both ends."""
    import numpy as np
    import polyline

    from app.api.geometry import line_geometry

    line = np.array([[-8.61097701, 41.14562502], [-8.610977, 41.145625], [-8.610354, 41.145676], [-8.61, 41.1457]])
    coordinates = line_geometry(line, "geojson")["coordinates"]
    assert coordinates == [[-8.610977, 41.145625], [-8.610354, 41.145676], [-8.61, 41.1457]]
    assert len(polyline.decode(line_geometry(line, "polyline6"), 6)) == 3
    tail = np.array([[-8.61, 41.14], [-8.6, 41.14], [-8.60000001, 41.14000001]])
    assert line_geometry(tail, "geojson")["coordinates"] == [[-8.61, 41.14], [-8.6, 41.14]]
    point = np.array([[-8.6, 41.1], [-8.6, 41.1]])
    assert len(line_geometry(point, "geojson")["coordinates"]) == 2  # a line keeps both ends
    # Rounded at once, as Python rounds each number: the double nearest the 6-decimal value (so JSON prints it).
    many = np.random.default_rng(5).uniform([-8.7, 41.1], [-8.5, 41.2], (2000, 2))
    assert line_geometry(many, "geojson")["coordinates"] == [[round(x, 6), round(y, 6)] for x, y in many.tolist()]


def test_a_body_nested_too_deeply_is_a_400_on_every_path(world, client):
    deep = b"[" * 10_000 + b"]" * 10_000
    for path in ("/v1/destinations/predict", "/v1/trips", "/v1/match"):
        body = b'{"user_id": "' + world.user.encode() + b'", "points": ' + deep + b"}"
        response = client.post(path, content=body, headers={**world.headers(), "content-type": "application/json"})
        assert response.status_code == 400, (path, response.status_code, response.text[:200])
        assert response.headers["content-type"].startswith("application/problem+json")
        assert "nested too deeply" in response.json()["detail"] or "not valid JSON" in response.json()["detail"]


def test_malformed_json_names_the_problem_not_a_character_as_a_field(world, client):
    for path in ("/v1/destinations/predict", "/v1/trips", "/v1/match"):
        response = client.post(
            path,
            content=b'{"user_id": "u",\n "points": [1, }',
            headers={**world.headers(), "content-type": "application/json"},
        )
        assert response.status_code == 400, response.text
        body = response.json()
        assert body["errors"][0]["field"] == "request", body
        assert body["detail"].startswith("request: the body is not valid JSON"), body
        assert "at line 2, column 16" in body["detail"], body  # the "}" where a value was expected


def test_cors_is_off_by_default_and_answers_allowed_origins_on_every_path(world, client):
    from fastapi.testclient import TestClient

    from app.api import create_app

    preflight = {"Origin": "https://app.example.com", "Access-Control-Request-Method": "POST",
                 "Access-Control-Request-Headers": "authorization,content-type"}  # fmt: skip
    off = client.options("/v1/destinations/predict", headers=preflight)
    assert "access-control-allow-origin" not in off.headers
    trip = world.fresh_trips[2]
    points = world.timed_points(trip[: len(trip) // 2])
    body = {"user_id": world.user, "points": points, "k": 2}
    with TestClient(create_app(world.settings(cors_origins=["https://app.example.com"]))) as allowed:
        answer = allowed.options("/v1/destinations/predict", headers=preflight)
        assert answer.status_code == 200, answer.text
        assert answer.headers["access-control-allow-origin"] == "https://app.example.com"
        assert "authorization" in answer.headers["access-control-allow-headers"].lower()
        # The fast path's answers carry the header too, and an unlisted origin gets none.
        origin = {"Origin": "https://app.example.com", **world.headers(world.client_key)}
        predicted = allowed.post("/v1/destinations/predict", json=body, headers=origin)
        assert predicted.status_code == 200 and predicted.headers["access-control-allow-origin"] == origin["Origin"]
        other = allowed.post(
            "/v1/destinations/predict", json=body, headers={**origin, "Origin": "https://elsewhere.example"}
        )
        assert "access-control-allow-origin" not in other.headers


def test_ending_a_trip_needs_no_body_and_both_spellings_of_personalised_route(world, client):
    headers = world.headers(world.client_key)
    trip_id = client.post("/v1/trips", json={"user_id": world.user}, headers=headers).json()["trip_id"]
    ended = client.post(f"/v1/trips/{trip_id}/end", headers=headers)
    assert ended.status_code == 200, ended.text
    assert ended.json()["status"] == "ended"
    _, origin, destination = _od(world)
    for profile in ("personalized", "personalised"):
        response = client.get(
            "/v1/routes", params={"origin": origin, "destination": destination, "user_id": world.user,
                                  "profile": profile}, headers=headers,
        )  # fmt: skip
        assert response.status_code == 200, (profile, response.text)
        assert response.json()["weights"] is not None


def test_coordinate_errors_say_what_to_fix(world, client):
    headers = world.headers(world.client_key)
    _, origin, destination = _od(world)
    lon, lat = (float(v) for v in origin.split(","))
    for bad in ("nan,41.1", "-8.61;41.15", "-8.61"):
        response = client.get(
            "/v1/routes", params={"origin": bad, "destination": destination, "user_id": world.user}, headers=headers
        )
        assert response.status_code == 400, response.text
        assert response.json()["errors"][0] == {"field": "origin", "message": ANY_LONLAT}, response.json()
    swapped = client.get(
        "/v1/routes", params={"origin": f"{lat},{lon}", "destination": destination, "user_id": world.user},
        headers=headers,
    )  # fmt: skip
    assert swapped.status_code == 400 and swapped.json()["code"] == "NoSegment"
    assert "it looks like [lat, lon]" in swapped.json()["detail"], swapped.json()
    far = client.get(
        "/v1/routes", params={"origin": "10.0,10.0", "destination": destination, "user_id": world.user},
        headers=headers,
    )  # fmt: skip
    assert far.status_code == 400 and "the network spans lon" in far.json()["detail"], far.json()
    off_map = client.post(
        "/v1/destinations/predict",
        json={"user_id": world.user, "points": [[lat, lon, 0.0], [lat, lon + 0.0001, 15.0]]}, headers=headers,
    )  # fmt: skip
    assert off_map.status_code == 400, off_map.text
    assert off_map.json()["detail"].startswith("points.0 [") and "[lat, lon]" in off_map.json()["detail"]


class _LonLatMessage(str):
    def __eq__(self, other):
        return isinstance(other, str) and other.startswith("expected LON,LAT in degrees")

    __hash__ = str.__hash__


ANY_LONLAT = _LonLatMessage()


def test_matching_a_trace_that_is_nowhere_near_a_road_is_a_400_as_predict_answers_it(world, client):
    response = client.post(
        "/v1/match", json={"points": [[10.0, 10.0, 0.0], [10.0001, 10.0, 15.0]]}, headers=world.headers()
    )
    assert response.status_code == 400, response.text
    assert response.json()["code"] == "NoSegment" and response.json()["errors"][0]["field"] == "points.0"
    assert "the network spans lon" in response.json()["detail"]


def test_points_may_be_arrays_or_objects_in_predict_and_match_alike(world, client):
    trip = world.fresh_trips[2]
    points = world.timed_points(trip[: len(trip) * 2 // 3])
    objects = [{"lon": lon, "lat": lat, "t": t, "seq": i} for i, (lon, lat, t) in enumerate(points)]
    headers = world.headers(world.client_key)
    as_arrays = client.post("/v1/destinations/predict", json={"user_id": world.user, "points": points}, headers=headers)
    as_objects = client.post(
        "/v1/destinations/predict", json={"user_id": world.user, "points": objects}, headers=headers
    )
    assert as_arrays.status_code == as_objects.status_code == 200, as_objects.text
    assert as_arrays.json() == as_objects.json()
    matched = [client.post("/v1/match", json={"points": p}, headers=headers) for p in (points, objects)]
    assert matched[0].status_code == matched[1].status_code == 200 and matched[0].json() == matched[1].json()
    wrong = client.post(
        "/v1/destinations/predict", json={"user_id": world.user, "points": [{"lon": 1.0, "lat": 2.0}] * 2},
        headers=headers,
    )  # fmt: skip
    assert wrong.status_code == 400


def test_huge_numbers_and_odd_encodings_are_400s_naming_the_problem(world, client):
    """A number past JSON's float range, an integer of thousands of digits, a body in Latin-1: each a 400 that
    says what is wrong, on every body path (never a 500)."""
    headers = {**world.headers(), "content-type": "application/json"}
    huge_float = b'{"user_id": "u", "points": [[1e400, 41.15, 0], [-8.61, 41.15, 15]]}'
    huge_int = b'{"user_id": "u", "k": ' + b"9" * 5000 + b', "points": [[-8.61, 41.15, 0]]}'
    latin1 = '{"user_id": "Jos\u00e9", "points": [[-8.61, 41.15, 0]]}'.encode("latin-1")
    cases = [(path, huge_float, "finite") for path in ("/v1/destinations/predict", "/v1/match")] + [
        (path, body, words)
        for path in ("/v1/destinations/predict", "/v1/match", "/v1/trips")
        for body, words in ((huge_int, "digits"), (latin1, "not UTF-8"))
    ]
    for path, body, words in cases:
        response = client.post(path, content=body, headers=headers)
        assert response.status_code == 400, (path, body[:40], response.text)
        assert response.headers["content-type"].startswith("application/problem+json")
        assert words in response.json()["detail"], (path, body[:40], response.json()["detail"])
