"""Incidents over the API: a closure re-routes the next answer and its expiry (or deletion) restores it; a
slowdown lengthens durations; polygons, listing, validation and the admin key."""

from __future__ import annotations

import time

import numpy as np

from models.maxent.destinations import SegmentIndex
from tests.app.api.test_api import od, routes_between


def _busiest(world, client, route):
    """The inner segment of the route that trips between its ends visit most (the path density)."""
    _, origin, destination = od(world)
    density = client.get(
        "/v1/path-density",
        params={"origin": origin, "destination": destination, "user_id": world.user, "min_probability": 0.0},
        headers=world.headers(world.client_key),
    ).json()
    visits = {f["properties"]["segment_id"]: f["properties"]["expected_visits"] for f in density["features"]}
    inner = route["segments"][1:-1]
    return max(inner, key=lambda s: visits.get(s, 0.0))


def test_a_closure_reroutes_at_once_and_its_expiry_restores(world, client):
    before = routes_between(world, client)["routes"][0]
    fastest_before = routes_between(world, client, profile="fastest")["routes"][0]
    busiest = _busiest(world, client, before)
    ends = time.time() + 4.0
    created = client.post(
        "/v1/admin/incidents",
        json={"kind": "closed", "where": {"segments": [busiest]}, "ends_at": ends, "description": "roadworks"},
        headers=world.headers(),
    )
    assert created.status_code == 201, created.text
    incident = created.json()
    assert incident["active"] and incident["segments"] == [busiest] and incident["kind"] == "closed"
    during = routes_between(world, client)["routes"][0]
    assert busiest not in during["segments"] and during["segments"] != before["segments"]
    if busiest in fastest_before["segments"]:
        assert busiest not in routes_between(world, client, profile="fastest")["routes"][0]["segments"]
    listed = client.get("/v1/admin/incidents", headers=world.headers()).json()["incidents"]
    assert [i["id"] for i in listed if i["active"]] == [incident["id"]]
    time.sleep(max(ends - time.time(), 0.0) + 0.3)
    after = routes_between(world, client)["routes"][0]
    assert after["segments"] == before["segments"]
    assert client.get("/v1/admin/incidents", headers=world.headers()).json()["incidents"] == []
    ended = client.get("/v1/admin/incidents", params={"include_ended": True}, headers=world.headers()).json()
    assert [i["id"] for i in ended["incidents"]] == [incident["id"]] and not ended["incidents"][0]["active"]


def test_a_slowdown_lengthens_durations_and_deleting_it_restores(world, client):
    before = routes_between(world, client, profile="fastest")["routes"][0]
    inner = before["segments"][1:-1]
    created = client.post(
        "/v1/admin/incidents",
        json={"kind": "slow", "factor": 3.0, "where": {"segments": inner}, "ends_at": time.time() + 600},
        headers=world.headers(),
    ).json()
    during = routes_between(world, client, profile="fastest")["routes"][0]
    if during["segments"] == before["segments"]:
        assert during["duration_s"] > 1.5 * before["duration_s"]
    else:  # another way became faster: still slower than before, faster than staying
        assert before["duration_s"] < during["duration_s"]
    assert client.delete(f"/v1/admin/incidents/{created['id']}", headers=world.headers()).status_code == 204
    assert client.get(f"/v1/admin/incidents/{created['id']}", headers=world.headers()).status_code == 404
    again = routes_between(world, client, profile="fastest")["routes"][0]
    assert again["segments"] == before["segments"] and again["duration_s"] == before["duration_s"]


def test_a_polygon_selects_the_segments_inside_it(world, client):
    network = world.network
    segment = int(np.argmax(network.length_m))
    lon, lat = SegmentIndex(network).lonlat[segment]  # the segment's midpoint
    d = 2e-4
    ring = [[lon - d, lat - d], [lon + d, lat - d], [lon + d, lat + d], [lon - d, lat + d]]
    created = client.post(
        "/v1/admin/incidents",
        json={"kind": "closed", "where": {"polygon": ring}, "ends_at": time.time() + 60},
        headers=world.headers(),
    )
    assert created.status_code == 201, created.text
    body = created.json()
    assert segment in body["segments"] and len(body["segments"]) < 10
    client.delete(f"/v1/admin/incidents/{body['id']}", headers=world.headers())


def test_bad_incidents_are_refused_by_name(world, client):
    soon = time.time() + 60
    one = {"segments": [1]}
    cases = [
        ({"kind": "closed", "ends_at": soon}, "where"),
        ({"kind": "closed", "where": {"segments": [1], "polygon": [[0, 0], [1, 0], [1, 1]]}, "ends_at": soon}, "where"),
        ({"kind": "slow", "where": one, "ends_at": soon}, "factor"),
        ({"kind": "closed", "factor": 2.0, "where": one, "ends_at": soon}, "factor"),
        ({"kind": "slow", "factor": 1.0, "where": one, "ends_at": soon}, "factor"),
        ({"kind": "closed", "where": {"segments": []}, "ends_at": soon}, "segments"),
        ({"kind": "closed", "where": {"segments": [10**9]}, "ends_at": soon}, "has segments 0.."),
        ({"kind": "closed", "where": one, "ends_at": time.time() - 10}, "must be after"),
        ({"kind": "closed", "where": one, "ends_at": soon + 400 * 86400}, "lasts at most"),
        (
            {"kind": "closed", "where": {"polygon": [[0.0, 0.0], [0.001, 0.0], [0.001, 0.001]]}, "ends_at": soon},
            "no segment",
        ),
        ({"kind": "flooded", "where": one, "ends_at": soon}, "kind"),
    ]
    for body, words in cases:
        response = client.post("/v1/admin/incidents", json=body, headers=world.headers())
        assert response.status_code in (400, 422), (body, response.text)
        assert words in response.text, (body, response.text)
    assert client.get("/v1/admin/incidents", headers=world.headers()).json()["incidents"] == []
    forbidden = client.post(
        "/v1/admin/incidents",
        json={"kind": "closed", "where": {"segments": [1]}, "ends_at": soon},
        headers=world.headers(world.client_key),
    )
    assert forbidden.status_code == 403


def test_a_closure_shows_in_a_live_trip_at_its_next_answer(world, client):
    # The first trip whose answer after a third of its points has a remaining route of a few segments (where
    # the trip most likely ends at the car, there is no route to close).
    for trip in world.fresh_trips:
        points = world.timed_points(trip)
        trip_id = world.start_trip(client)
        third = points[: len(points) // 3]
        payload = [{"seq": i, "lon": p[0], "lat": p[1], "t": p[2]} for i, p in enumerate(third)]
        first = client.post(f"/v1/trips/{trip_id}/points", json={"points": payload}, headers=world.headers()).json()
        if first["route"] is not None and len(first["route"]["segments"]) > 3:
            break
    assert first["route"] is not None and len(first["route"]["segments"]) > 3
    ahead = first["route"]["segments"][2]
    incident = client.post(
        "/v1/admin/incidents",
        json={"kind": "closed", "where": {"segments": [ahead]}, "ends_at": time.time() + 600},
        headers=world.headers(),
    ).json()
    then = client.get(f"/v1/trips/{trip_id}", headers=world.headers()).json()
    assert then["route"] is None or ahead not in then["route"]["segments"]
    assert ahead not in [d["segment_id"] for d in then["destinations"]]  # nobody ends on a closed road
    client.delete(f"/v1/admin/incidents/{incident['id']}", headers=world.headers())
    restored = client.get(f"/v1/trips/{trip_id}", headers=world.headers()).json()
    assert restored["route"]["segments"] == first["route"]["segments"]
