"""A newcomer's first hour, scripted: a fresh data directory, ``procab demo``, ``procab serve``, every curl of the
README's API section as it is written (run by a shell), then the mistakes a newcomer makes — swapped
coordinates, malformed JSON, a bad point, an unknown user, an off-map trace — each answered with its status and
an error that names the fix."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from benchmarks.servers import free_port, wait_until_ok
from tests.conftest import REPO

pytestmark = pytest.mark.skipif(
    shutil.which("bash") is None or shutil.which("curl") is None, reason="the README's calls are curl in a shell"
)


def readme_calls() -> tuple[str, list[str]]:
    """The README's API section: its assignment line (H, J, API) and each curl command, comments dropped."""
    text = (REPO / "README.md").read_text()
    section = text[text.index("## The API at a glance") :]
    block = section[section.index("```sh\n") + 6 :]
    block = block[: block.index("```")]
    lines = [re.sub(r"\s+#.*$", "", line).strip() for line in block.splitlines()]
    assignments = next(line for line in lines if line.startswith("H="))
    calls = [call.strip() for line in lines if line.startswith("curl") for call in line.split("; ")]
    return assignments, calls


class Newcomer:
    """The served demo, called as a newcomer would: the README's shell lines, or one request."""

    def __init__(self, port: int, key: str, env: dict[str, str]) -> None:
        self.port, self.key, self.env = port, key, env
        self.base = f"http://127.0.0.1:{port}"

    def shell(self, assignments: str, call: str, **variables: str) -> tuple[int, str]:
        """One README curl line run by bash (the port swapped for the test's), as (status, body)."""
        call = call.replace("http://127.0.0.1:8000", self.base).replace("curl ", "curl -s -w '\\n%{http_code}' ", 1)
        script = assignments.replace("http://127.0.0.1:8000", self.base) + "\n" + call
        done = subprocess.run(
            ["bash", "-c", script], env={**self.env, "KEY": self.key, **variables}, capture_output=True, text=True,
            timeout=120,
        )  # fmt: skip
        assert done.returncode == 0, (call, done.stderr)
        body, _, status = done.stdout.rpartition("\n")
        return int(status), body

    def request(self, method: str, path: str, body: bytes | None = None) -> tuple[int, dict[str, Any]]:
        headers = {"Authorization": f"Bearer {self.key}", "Content-Type": "application/json"}
        request = urllib.request.Request(self.base + path, data=body, headers=headers, method=method)
        try:
            with urllib.request.urlopen(request, timeout=60) as answer:
                return answer.status, json.loads(answer.read())
        except urllib.error.HTTPError as error:
            return error.code, json.loads(error.read())


@pytest.fixture(scope="module")
def newcomer(tmp_path_factory):
    data_dir: Path = tmp_path_factory.mktemp("newcomer")
    port = free_port()
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"  # the venv's procab
    env = {**os.environ, "PATH": path, "PROCAB_DATA_DIR": str(data_dir)}
    demo = subprocess.run(["procab", "demo", "--port", str(port)], env=env, capture_output=True, text=True,
                          timeout=600)  # fmt: skip
    assert demo.returncode == 0, demo.stderr
    admin = re.search(r"An admin key:\s+(pk_\S+)", demo.stdout)
    assert admin, demo.stdout
    server = subprocess.Popen(
        ["procab", "serve", "--port", str(port)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        wait_until_ok(f"http://127.0.0.1:{port}/readyz", server, 240, poll_s=0.5)
        yield Newcomer(port, admin.group(1), env)
    finally:
        server.terminate()
        server.wait(timeout=60)


def test_every_curl_in_the_readme_answers_as_it_says(newcomer):
    assignments, calls = readme_calls()
    assert len(calls) >= 10
    answers: dict[str, tuple[int, str]] = {}
    trip = ""
    for call in calls:
        status, body = newcomer.shell(assignments, call, TRIP=trip)
        answers[call] = (status, body)
        assert 200 <= status < 300, (call, status, body)
        if call.endswith("""$API/trips -d '{"user_id":"driver-g0-u0"}'"""):
            trip = json.loads(body)["trip_id"]
    assert trip, "the README starts a live trip"
    retrain = next(v for k, v in answers.items() if "admin/retrain" in k)
    assert retrain[0] == 202 and "job_id" in json.loads(retrain[1])
    routes = next(v for k, v in answers.items() if "/routes?" in k)
    assert json.loads(routes[1])["weights"]["fallback"] is None  # the demo's driver has weights of their own


def test_the_mistakes_a_newcomer_makes_are_400s_that_name_the_fix(newcomer):
    # lat,lon instead of lon,lat: the swap is named, with the coordinates as they should be.
    status, body = newcomer.request("GET", "/v1/routes?origin=41.15,-8.61&destination=-8.60,41.16&user_id=u1")
    assert status == 400 and body["code"] == "NoSegment"
    assert "looks like [lat, lon]" in body["detail"] and "[-8.61, 41.15]" in body["detail"]
    # Not a coordinate at all: the expected form, with an example.
    status, body = newcomer.request("GET", "/v1/routes?origin=nan,41.15&destination=-8.60,41.16&user_id=u1")
    assert status == 400 and "expected LON,LAT" in body["detail"] and "e.g. -8.6109,41.1496" in body["detail"]
    # Malformed JSON: where it broke, by line and column.
    broken = b'{"user_id": "u1",\n "points": [[-8.61, 41.15, 0],\n [-8.611, 41.151, 15]]]}'
    status, body = newcomer.request("POST", "/v1/destinations/predict", broken)
    assert status == 400 and "not valid JSON" in body["detail"] and "line 3, column 23" in body["detail"]
    assert body["errors"][0]["field"] == "request"
    # A bad point: its index, what is wrong with it and what a point is.
    bad = {"user_id": "u1", "points": [[-8.61, 41.15, 0], [-8.611, 95, 15]]}
    status, body = newcomer.request("POST", "/v1/destinations/predict", json.dumps(bad).encode())
    assert status == 400 and [e["field"] for e in body["errors"]] == ["points.1"]
    assert body["errors"][0]["message"].startswith("latitude must be at most 90 (got 95); a point is [lon, lat, t]")
    # An unknown user is answered, and marked.
    points = {"user_id": "nobody-called-that", "points": [[-8.61, 41.15, 0], [-8.611, 41.151, 15]]}
    status, body = newcomer.request("POST", "/v1/destinations/predict", json.dumps(points).encode())
    assert status == 200 and body["weights"]["fallback"] == "unknown_user"
    # A trace nowhere near the map: refused as predict refuses it, with where the map is.
    paris = {"points": [[2.35, 48.85, 0], [2.351, 48.851, 15]]}
    status, body = newcomer.request("POST", "/v1/match", json.dumps(paris).encode())
    assert status == 400 and body["code"] == "NoSegment" and body["errors"][0]["field"] == "points.0"
    assert "the network spans lon" in body["detail"]
    # A body sent without saying it is JSON (curl -d's default): 415, naming the header.
    request = urllib.request.Request(
        newcomer.base + "/v1/match", data=json.dumps(paris).encode(), method="POST",
        headers={"Authorization": f"Bearer {newcomer.key}", "Content-Type": "application/x-www-form-urlencoded"},
    )  # fmt: skip
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(request, timeout=60)
    assert refused.value.code == 415 and "application/json" in json.loads(refused.value.read())["detail"]
