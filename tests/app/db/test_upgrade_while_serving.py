"""An upgrade while the previous release serves: the code of the commit before the newest migration (checked out
from this repository's history) builds a deployment and serves it; ``procab db upgrade`` of this version runs
beside it; the old server's reads (routes, predictions, the network list) answer 200 throughout and after; this
version then serves the upgraded database with the same routes. On both backends."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import pytest

from benchmarks.servers import free_port, wait_until_ok
from tests.conftest import REPO, _fresh_postgres

RUN = [sys.executable, "-c", "from app.cli import main; main()"]


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, check=True).stdout.strip()


@pytest.fixture(scope="module")
def previous_release(tmp_path_factory):
    """A worktree of the commit before the one that added the newest migration."""
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("the previous release is checked out from this repository's git history")
    newest = sorted((REPO / "migrations" / "versions").glob("[0-9]*.py"))[-1]
    added = _git("log", "-1", "--format=%H", "--diff-filter=A", "--", str(newest.relative_to(REPO)))
    folder = tmp_path_factory.mktemp("previous") / "tree"
    _git("worktree", "add", "--detach", str(folder), f"{added}^")
    try:
        yield folder
    finally:
        subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(folder)], capture_output=True)


def _serve(cwd: Path, env: dict[str, str]) -> tuple[subprocess.Popen, str]:
    port = free_port()
    server = subprocess.Popen([*RUN, "serve", "--port", str(port)], cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    wait_until_ok(f"{base}/readyz", server, 180, poll_s=0.3)
    return server, base


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_upgrading_beside_the_previous_release_keeps_its_reads_answering(backend, previous_release, tmp_path):
    drop = None
    if backend == "postgresql":
        base_url = os.environ.get("PROCAB_TEST_PG_URL")
        if not base_url:
            pytest.skip("PostgreSQL tests need PROCAB_TEST_PG_URL")
        url, drop = _fresh_postgres(base_url)
    else:
        url = f"sqlite:///{tmp_path / 'procab.db'}"
    env = {**os.environ, "PROCAB_DATA_DIR": str(tmp_path), "PROCAB_DATABASE_URL": url,
           "PROCAB_RATE_LIMIT_PER_S": "1e9", "PROCAB_RATE_LIMIT_BURST": "1e9"}  # fmt: skip
    old = {"cwd": previous_release, "env": env, "capture_output": True, "text": True, "timeout": 600}
    servers = []
    try:
        assert subprocess.run([*RUN, "db", "upgrade"], **old).returncode == 0  # type: ignore[call-overload]
        demo = subprocess.run([*RUN, "demo"], **old)  # type: ignore[call-overload]
        assert demo.returncode == 0, demo.stderr[-2000:]
        made = subprocess.run([*RUN, "keys", "create", "--role", "admin"], **old)  # type: ignore[call-overload]
        key = next(word for word in made.stdout.split() if word.startswith("pk_"))
        headers = {"Authorization": f"Bearer {key}"}
        server, base = _serve(previous_release, env)
        servers.append(server)
        with httpx.Client(base_url=base, headers=headers, timeout=30) as http:
            user = "driver-g0-u0"
            trips = http.get(f"/v1/users/{user}/trips", params={"limit": 3}).json()["trips"]
            trace = http.get(f"/v1/users/{user}/trips/{trips[0]['trip_id']}").json()["coordinates"]
            ends = {"origin": f"{trace[0][0]},{trace[0][1]}", "destination": f"{trace[-1][0]},{trace[-1][1]}"}
            before = http.get("/v1/routes", params={**ends, "user_id": user}).json()["routes"][0]["segments"]
            for _ in range(2):  # its first calls compile its kernels (a new checkout has no cache of them)
                assert http.post("/v1/destinations/predict", json={"user_id": user, "points": trace[:4]}).is_success
        answers: Counter[int] = Counter()
        stop = threading.Event()

        def read() -> None:
            with httpx.Client(base_url=base, headers=headers, timeout=30) as http:
                while not stop.is_set():
                    for call in (
                        lambda: http.get("/v1/routes", params={**ends, "user_id": user}),
                        lambda: http.post("/v1/destinations/predict", json={"user_id": user, "points": trace[:4]}),
                        lambda: http.get("/v1/networks"),
                    ):
                        try:
                            answers[call().status_code] += 1
                        except httpx.TransportError:
                            answers[0] += 1
                    time.sleep(0.02)

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        time.sleep(1.0)
        upgraded = subprocess.run([*RUN, "db", "upgrade"], cwd=REPO, env=env, capture_output=True, text=True,
                                  timeout=300)  # fmt: skip
        assert upgraded.returncode == 0, upgraded.stderr
        time.sleep(2.0)
        stop.set()
        reader.join(30)
        assert answers and set(answers) == {200}, answers  # every read answered, during the upgrade and after
        assert sum(answers.values()) > 30
        server.terminate()
        server.wait(30)
        servers.clear()
        current, base = _serve(REPO, env)
        servers.append(current)
        with httpx.Client(base_url=base, headers=headers, timeout=30) as http:
            after = http.get("/v1/routes", params={**ends, "user_id": user})
            assert after.status_code == 200, after.text
            assert after.json()["routes"][0]["segments"] == before
    finally:
        for server in servers:
            server.terminate()
            server.wait(30)
        if drop is not None:
            drop()
