"""The API as users meet it: a real `procab serve --workers 2` process over HTTP, and the published
OpenAPI document."""

import json
import os
import signal
import subprocess
import sys
from unittest.mock import ANY

import httpx
import numpy as np

from app.api.openapi import render
from benchmarks.servers import free_port, wait_until_ok
from tests.app.api.conftest import build_world
from tests.conftest import REPO


def test_openapi_document_is_up_to_date():
    published = (REPO / "openapi" / "openapi.json").read_text()
    assert published == render(), "openapi/openapi.json is stale: run `make openapi`"


def test_docs_have_an_authorize_button_and_an_example_for_every_body():
    document = json.loads((REPO / "openapi" / "openapi.json").read_text())
    assert document["components"]["securitySchemes"]["apiKey"] == {
        "type": "http", "scheme": "bearer", "description": ANY,
    }  # fmt: skip
    schemas = document["components"]["schemas"]
    bodies = 0
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            names = [p["name"].lower() for p in operation.get("parameters", [])]
            assert "authorization" not in names, (method, path)  # the Authorize button sends it
            if path.startswith("/v1/"):
                assert operation.get("security") == [{"apiKey": []}], (method, path)
            else:
                assert "security" not in operation, (method, path)
            body = operation.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
            if body is None:
                continue
            bodies += 1
            if "examples" in body:  # written out in place (/v1/match)
                continue
            refs = [body] if "$ref" in body else body.get("oneOf", body.get("anyOf", []))
            refs = [ref for ref in refs if "$ref" in ref]
            assert refs, (method, path)
            for ref in refs:
                component = schemas[ref["$ref"].rsplit("/", 1)[-1]]
                assert component.get("examples"), (method, path, ref)
    assert bodies >= 7


def test_two_uvicorn_workers_serve_a_live_trip_point_by_point(tmp_path):
    world = build_world(f"sqlite:///{tmp_path / 'procab.db'}", tmp_path)
    port = free_port()
    server = subprocess.Popen(
        [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(tmp_path),
         "--database", world.url, "serve", "--port", str(port), "--workers", "2"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, headers=world.headers(world.client_key), timeout=30) as http:
            wait_until_ok(f"{base}/readyz", server, 60, poll_s=0.2)
            trip = world.fresh_trips[0]
            points = world.timed_points(trip)
            trip_id = http.post("/v1/trips", json={"user_id": world.user}).json()["trip_id"]
            goal = world.network.geometry(int(trip[-1]))[-1]
            last = None
            for seq, (lon, lat, t) in enumerate(points):
                # Each request may land on either worker: the trip lives in the database.
                response = http.post(
                    f"/v1/trips/{trip_id}/points", json={"points": [{"seq": seq, "lon": lon, "lat": lat, "t": t}]}
                )
                assert response.status_code == 200, response.text
                last = response.json()
            assert last["points"] == len(points)
            top = np.asarray(last["destinations"][0]["location"])
            metres = np.hypot((top[0] - goal[0]) * np.cos(np.radians(goal[1])), top[1] - goal[1]) * 111_195.0
            assert metres < 300.0
            assert http.post(f"/v1/trips/{trip_id}/end", json={"keep": False}).json()["status"] == "ended"
            assert http.get("/v1/routes").status_code == 400  # missing parameters: problem+json, not a crash
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)


def test_every_error_code_the_server_sends_is_documented_with_its_meaning():
    import re

    from app.api.errors import ERROR_CODES

    sent = set()
    for path in (REPO / "app").rglob("*.py"):
        text = path.read_text()
        sent |= set(re.findall(r'ApiError\(\s*\d{3},\s*"([A-Za-z]+)"', text))
        sent |= set(re.findall(r'return \d{3}, "([A-Za-z]+)"', text))
        sent |= set(re.findall(r'_refuse\(scope, receive, send, \d{3}, "([A-Za-z]+)"', text))
        sent |= set(re.findall(r'\d{3}: "([A-Z][A-Za-z]+)"', text)) & {"MethodNotAllowed", "NotFound", "Unauthorized"}
        sent |= set(re.findall(r'"code": "([A-Za-z]+)"', text))
    assert sent and sent <= set(ERROR_CODES), sorted(sent - set(ERROR_CODES))
    document = json.loads((REPO / "openapi" / "openapi.json").read_text())
    code = document["components"]["schemas"]["Problem"]["properties"]["code"]
    assert code["enum"] == list(ERROR_CODES) and "TripEnded (409" in code["description"]
