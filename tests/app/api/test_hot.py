"""The live-point update, routes and predictions served before FastAPI's stack (``app.api.hot``) answer
exactly as the routers' own handlers do — the same answers, the same errors, the same limits, the same
metrics."""

from __future__ import annotations

import json

import pytest
from fastapi.testclient import TestClient

from app.api import create_app


@pytest.fixture(scope="module")
def hot_paths(tmp_path_factory):
    """The fast path of an app over an empty data directory (matching needs no database)."""
    from app.settings import Settings

    data_dir = tmp_path_factory.mktemp("hot")
    return create_app(Settings(data_dir=data_dir)).hot


def _without_hot_path(settings):
    app = create_app(settings)
    app.hot = None  # every request through FastAPI's middleware, router and dependencies
    return app


def _comparable(answer: dict) -> dict:
    return {key: value for key, value in answer.items() if key not in ("trip_id",)}


@pytest.mark.parametrize(
    ("method", "path", "trip"),
    [
        ("POST", "/v1/trips/abc/points", "abc"),
        ("POST", "/v1/trips/a b/points", "a b"),
        ("GET", "/v1/trips/abc/points", None),
        ("POST", "/v1/trips//points", None),
        ("POST", "/v1/trips/abc/points/", None),
        ("POST", "/v1/trips/a/b/points", None),
        ("POST", "/v1/trips/abc/end", None),
    ],
)
def test_only_the_live_point_update_takes_the_hot_path(method, path, trip, hot_paths):
    found = hot_paths.find({"type": "http", "method": method, "path": path})
    points = found is not None and found[0].path == "/v1/trips/{trip_id}/points"
    assert (found[1]["trip_id"] if points else None) == trip


@pytest.mark.parametrize(
    ("method", "path", "route"),
    [
        ("POST", "/v1/trips/abc/points", "/v1/trips/{trip_id}/points"),
        ("GET", "/v1/routes", "/v1/routes"),
        ("POST", "/v1/routes", None),
        ("GET", "/v1/routes/", None),
        ("GET", "/v1/path-density", None),
        ("POST", "/v1/destinations/predict", "/v1/destinations/predict"),
        ("GET", "/v1/destinations/predict", None),
        ("POST", "/v1/destinations/predict/x", None),
    ],
)
def test_the_hot_routes(method, path, route, hot_paths):
    found = hot_paths.find({"type": "http", "method": method, "path": path})
    assert (found[0].path if found else None) == route
    assert hot_paths.find({"type": "websocket", "method": method, "path": path}) is None


def test_the_hot_routes_are_the_routers_marked_ones(hot_paths):
    """The fast path is derived from the routers: exactly the handlers marked ``fast_path``, each called with
    the model of its own signature."""
    from app.api.routers import destinations, routes, trips

    found = {(hot.method, hot.path): hot for hot in hot_paths.routes}
    assert set(found) == {
        ("POST", "/v1/trips/{trip_id}/points"), ("GET", "/v1/routes"), ("POST", "/v1/destinations/predict"),
    }  # fmt: skip
    assert found["POST", "/v1/trips/{trip_id}/points"].route.endpoint is trips.add_points
    assert found["GET", "/v1/routes"].fast.source == "query" and found["GET", "/v1/routes"].fast.param == "q"
    assert found["GET", "/v1/routes"].route.endpoint is routes.routes
    assert found["POST", "/v1/destinations/predict"].fast.model.__name__ == "PredictIn"
    assert found["POST", "/v1/destinations/predict"].route.endpoint is destinations.predict


def test_a_handler_the_fast_path_cannot_call_is_refused_at_import():
    from app.api.hot import fast_path

    async def not_sync(body: dict) -> None: ...

    with pytest.raises(TypeError, match="one request model"):
        fast_path()(not_sync)


def _counting_hot_calls(app) -> list[str]:
    """The paths the hot path served (its handler was called), so a test can tell it was taken."""
    served: list[str] = []
    original = app.hot._serve

    def serve(hot, path, *args):
        served.append(path)
        return original(hot, path, *args)

    app.hot._serve = serve
    return served


def test_routes_and_predictions_answer_as_the_routers_do(world):
    """The same request to both paths: the same status, type and body, for answers and refusals alike (a
    refusal by the model is the router's own answer; one by the handler, or by the key, the hot path's)."""
    trip = world.timed_points(world.fresh_trips[0])
    (lon0, lat0, _), (lon1, lat1, _) = trip[0], trip[-1]
    # A set departure: by default it is the request's second, which two requests in a row may not share.
    ends = f"origin={lon0},{lat0}&destination={lon1},{lat1}&depart_at=1800000000"
    mine, yours = f"user_id={world.user}", "user_id=someone-else"
    headers = world.headers(world.client_key)
    hot_app = create_app(world.settings())
    served = _counting_hot_calls(hot_app)
    with TestClient(hot_app) as hot, TestClient(_without_hot_path(world.settings())) as plain:

        def both(method, url, *, json_body=None, raw=None, with_headers=headers):
            answers = []
            for client in (hot, plain):
                if raw is not None:
                    typed = {**with_headers, "content-type": "application/json"}
                    answers.append(client.request(method, url, content=raw, headers=typed))
                else:
                    answers.append(client.request(method, url, json=json_body, headers=with_headers))
            one, other = answers
            assert one.status_code == other.status_code, (url, one.text, other.text)
            assert one.headers["content-type"] == other.headers["content-type"]
            assert one.json() == other.json(), url
            return one.status_code

        for query in (
            f"{ends}&{mine}",
            f"{ends}&{mine}&alternatives=3&geometry=polyline6",
            f"{ends}&{mine}&profile=fastest",
            f"{ends}&{mine}&profile=shortest&origin_bearing=90&bearing_range=180",
            f"{ends}&{mine}&alternatives=9&alternatives=2",  # a repeated parameter: its last value
            f"{ends}&{mine}&unknown=1",  # not a parameter: ignored
        ):
            assert both("GET", f"/v1/routes?{query}") == 200
        assert len(served) == 6
        assert both("GET", f"/v1/routes?{ends}&{yours}") == 403  # the key acts for its user only
        assert both("GET", f"/v1/routes?origin=500,0&destination={lon1},{lat1}&{mine}") == 400  # the handler's
        assert both("GET", f"/v1/routes?{ends}&{mine}", with_headers={}) == 401
        assert len(served) == 9
        for refused in (f"{ends}&{mine}&alternatives=9", f"origin={lon0},{lat0}&{mine}", f"{ends}&origin=x&{mine}"):
            assert both("GET", f"/v1/routes?{refused}") == 400  # by the query's model: the router's answer
            assert both("GET", f"/v1/routes?{refused}", with_headers={}) == 401  # the key first, as there
        assert len(served) == 9

        body = {"user_id": world.user, "points": trip[: max(2, len(trip) // 2)], "k": 3}
        assert both("POST", "/v1/destinations/predict", json_body=body) == 200
        assert both("POST", "/v1/destinations/predict", json_body={**body, "user_id": "someone-else"}) == 403
        assert both("POST", "/v1/destinations/predict", json_body=body, with_headers={}) == 401
        assert len(served) == 12
        for bad in ({**body, "points": trip[:1]}, {**body, "k": 0}, {**body, "extra": 1}, [1, 2]):
            assert both("POST", "/v1/destinations/predict", json_body=bad) == 400
        assert both("POST", "/v1/destinations/predict", raw=b"{not json") == 400
        assert len(served) == 12
        metrics = hot.get("/metrics").text
    for method, route, count in (("GET", "/v1/routes", 6), ("POST", "/v1/destinations/predict", 1)):
        label = f'procab_request_seconds_count{{method="{method}",route="{route}",status="200"}}'
        rows = [row for row in metrics.splitlines() if row.startswith(label)]
        assert rows and float(rows[0].rsplit(" ", 1)[1]) == count, (label, rows)


def test_the_hot_path_answers_as_the_router_does(world):
    """Two trips fed the same points, one through each path: the same answers at every point, a retry and a
    bad request alike, and the request counted under the route's label."""
    points = world.timed_points(world.fresh_trips[2])
    headers = world.headers(world.client_key)
    with TestClient(create_app(world.settings())) as hot, TestClient(_without_hot_path(world.settings())) as plain:
        trips = {
            name: client.post("/v1/trips", json={"user_id": world.user}, headers=headers).json()["trip_id"]
            for name, client in (("hot", hot), ("plain", plain))
        }

        def both(body, *, raw: bytes | None = None, with_headers=headers):
            answers = []
            for name, client in (("hot", hot), ("plain", plain)):
                url = f"/v1/trips/{trips[name]}/points"
                if raw is None:
                    response = client.post(url, json=body, headers=with_headers)
                else:
                    response = client.post(
                        url, content=raw, headers={**with_headers, "content-type": "application/json"}
                    )
                answers.append(response)
            one, other = answers
            assert one.status_code == other.status_code, (one.text, other.text)
            assert one.headers["content-type"] == other.headers["content-type"]
            left, right = one.json(), other.json()
            if one.status_code != 200:  # problems name the path, which holds the trip id
                left["instance"], right["instance"] = (r.pop("instance").replace(trips[n], "ID")
                                                       for r, n in ((left, "hot"), (right, "plain")))  # fmt: skip
            assert _comparable(left) == _comparable(right)
            return one

        for seq, (lon, lat, t) in enumerate(points):
            answer = both({"points": [{"seq": seq, "lon": lon, "lat": lat, "t": t}], "k": 3})
            assert answer.status_code == 200
        assert answer.json()["destinations"]
        lon, lat, t = points[0]
        retry = both({"points": [{"seq": 0, "lon": lon, "lat": lat, "t": t}]})
        assert retry.json()["ignored"] == 1
        conflict = both({"points": [{"seq": 0, "lon": lon + 0.01, "lat": lat, "t": t}]})
        assert conflict.status_code == 409 and conflict.json()["code"] == "PointConflict"
        earlier = both({"points": [{"seq": len(points), "lon": lon, "lat": lat, "t": t - 1e3}]})
        assert earlier.status_code == 400 and "seq" in earlier.json()["detail"]
        # Refused by the body's model: handed to the router, whose answer it is.
        for bad in ({"points": []}, {"points": [{"seq": 1, "lon": 500, "lat": 0, "t": 1}]}, {"k": 3}, [1, 2]):
            assert both(bad).status_code == 400
        assert both(None, raw=b"{not json").status_code == 400
        # The key before the body, on both paths: a missing key is a 401 whatever the body.
        for body in ({"points": [{"seq": 99, "lon": lon, "lat": lat, "t": t + 1e4}]}, {"points": []}):
            assert both(body, with_headers={}).status_code == 401
        missing = [
            client.post("/v1/trips/no-such-trip/points", json={"points": [{"seq": 0, "lon": lon, "lat": lat, "t": t}]},
                        headers=headers)
            for client in (hot, plain)
        ]  # fmt: skip
        assert missing[0].status_code == missing[1].status_code == 404
        assert missing[0].json()["detail"] == missing[1].json()["detail"]
        other_users = world.headers(world.open_key)  # a key bound to no user may act for any
        assert both({"points": [{"seq": 99, "lon": lon, "lat": lat, "t": t + 1e4}]}, with_headers=other_users)
        metrics = hot.get("/metrics").text
    counted = [
        line for line in metrics.splitlines()
        if line.startswith("procab_request_seconds_count{") and 'route="/v1/trips/{trip_id}/points"' in line
    ]  # fmt: skip
    by_status = {line.split('status="')[1].split('"')[0]: float(line.rsplit(" ", 1)[1]) for line in counted}
    assert by_status["200"] >= len(points) + 2 and by_status["409"] == 1 and by_status["400"] >= 1, by_status


def test_the_hot_path_keeps_the_request_limits(world):
    headers = world.headers(world.client_key)
    with TestClient(create_app(world.settings(max_body_bytes=2_000))) as client:
        trip_id = client.post("/v1/trips", json={"user_id": world.user}, headers=headers).json()["trip_id"]
        url = f"/v1/trips/{trip_id}/points"
        big = {"points": [{"seq": i, "lon": -8.6, "lat": 41.1, "t": float(i)} for i in range(100)]}
        too_large = client.post(url, json=big, headers=headers)
        assert too_large.status_code == 413 and too_large.json()["code"] == "BodyTooLarge"
        body = json.dumps({"points": [{"seq": 0, "lon": -8.6, "lat": 41.1, "t": 0.0}]})
        as_text = client.post(url, content=body, headers={**headers, "content-type": "text/plain"})
        assert as_text.status_code == 415
        nul = client.post(
            url, content=body.replace("0.0", '"\\u0000"'), headers={**headers, "content-type": "application/json"}
        )
        assert nul.status_code == 400 and nul.json()["code"] == "InvalidValue"
        missing = client.post("/v1/trips/no-such-trip/points", content=body,
                              headers={**headers, "content-type": "application/json"})  # fmt: skip
        assert missing.status_code == 404 and missing.json()["code"] == "NotFound"
        assert missing.json()["instance"] == "/v1/trips/no-such-trip/points"


def test_the_key_check_hands_its_connection_back_and_requests_run_on_the_set_threads(world):
    """A FastAPI handler runs in a second hop to the thread pool: between the two, a request waiting for a
    thread must hold no pooled connection (under load, such requests emptied the pool and the running ones
    timed out waiting for a connection: 500s). And requests run on ``request_threads`` threads."""
    import anyio.to_thread

    from app.api.deps import authenticate, caller

    app = create_app(world.settings(request_threads=3))
    state = app.state.procab
    with state.factory() as db:
        who = caller(state, db, f"Bearer {world.client_key}")
        assert who.user == world.user and not db.in_transaction()
        assert authenticate(state, db, f"Bearer {world.client_key}") == who and db.in_transaction()

    async def tokens() -> float:
        return anyio.to_thread.current_default_thread_limiter().total_tokens

    with TestClient(app) as client:
        assert client.portal.call(tokens) == 3
