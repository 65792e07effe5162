"""The image's entrypoint (docker/entrypoint.sh), run outside Docker with the same commands the image runs,
and the compose file's shape."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from benchmarks.servers import free_port
from tests.conftest import REPO

ENTRYPOINT = REPO / "docker" / "entrypoint.sh"


def _environment(data_dir: Path, port: int) -> dict[str, str]:
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"  # the venv's procab
    return {**os.environ, "PATH": path, "PROCAB_DATA_DIR": str(data_dir), "PROCAB_HOST": "127.0.0.1",
            "PROCAB_PORT": str(port)}  # fmt: skip


@pytest.mark.skipif(shutil.which("sh") is None, reason="the entrypoint is a POSIX shell script")
def test_with_no_command_the_image_builds_the_demo_once_and_serves_it(tmp_path):
    port = free_port()
    env = _environment(tmp_path, port)
    server = subprocess.Popen(["sh", str(ENTRYPOINT)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        deadline, ready = time.monotonic() + 240, False
        while time.monotonic() < deadline and server.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2) as answer:
                    ready = answer.status == 200
                    break
            except OSError:
                time.sleep(1.0)
        assert ready, server.stdout.read().decode() if server.poll() is not None else "not ready in 240 s"
        assert (tmp_path / ".demo-built").exists()
    finally:
        server.terminate()
        server.wait(timeout=60)
    # A command goes to procab itself (the demo is not built again).
    done = subprocess.run(["sh", str(ENTRYPOINT), "network", "list"], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "demo" in done.stdout


def test_the_compose_file_runs_the_migration_before_the_api_and_the_worker():
    import yaml

    compose = yaml.safe_load((REPO / "docker" / "compose.yml").read_text())
    services = compose["services"]
    assert set(services) == {"db", "migrate", "api", "worker"}
    assert services["migrate"]["command"] == ["db", "upgrade"]
    for name in ("api", "worker"):
        assert services[name]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
        assert services[name]["environment"]["PROCAB_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert services["api"]["command"][0] == "serve"
    dockerfile = (REPO / "docker" / "Dockerfile").read_text()
    assert 'ENTRYPOINT ["procab-entrypoint"]' in dockerfile and "docker/entrypoint.sh" in dockerfile


def test_the_deploy_script_brings_up_a_city_with_its_key_as_compose_would(tmp_path, osm_fixture):
    """docker/deploy.sh run with compose played outside Docker (tests/app/compose_outside_docker.py: each
    service is the image's entrypoint with compose.yml's command): migrate, import, key, API and worker, on
    a fresh PostgreSQL database; the printed key then lists the imported network."""
    base = os.environ.get("PROCAB_TEST_PG_URL")
    if not base:
        pytest.skip("the compose deployment runs on PostgreSQL: PROCAB_TEST_PG_URL")
    import json
    import re
    import signal

    from tests.conftest import _fresh_postgres

    url, drop = _fresh_postgres(base)
    port, pids = free_port(), tmp_path / "pids"
    shim = REPO / "tests" / "app" / "compose_outside_docker.py"
    env = {**_environment(tmp_path / "data", port), "PROCAB_COMPOSE": f"{sys.executable} {shim}",
           "SHIM_DATABASE_URL": url, "SHIM_DATA_DIR": str(tmp_path / "data"), "SHIM_PORT": str(port),
           "SHIM_PIDS": str(pids)}  # fmt: skip
    try:
        done = subprocess.run(["sh", str(REPO / "docker" / "deploy.sh"), str(osm_fixture("crossroads.osm")), "town"],
                              env=env, capture_output=True, text=True, timeout=600)  # fmt: skip
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        assert [line for line in done.stdout.splitlines() if line.startswith("[")][-1] == "[5/5] the API and a worker"
        key = re.search(r"\bpk_[A-Za-z0-9_-]+", done.stdout)
        assert key, done.stdout
        request = urllib.request.Request(f"http://127.0.0.1:{port}/v1/networks",
                                         headers={"Authorization": f"Bearer {key.group(0)}"})  # fmt: skip
        with urllib.request.urlopen(request, timeout=10) as answer:
            networks = json.load(answer)["networks"]
        assert [n["name"] for n in networks] == ["town"]
        started = [int(p) for p in pids.read_text().split()]
        assert len(started) == 2, "the API and the worker"
        for pid in started:
            os.kill(pid, 0)  # both still running
    finally:
        for pid in (int(p) for p in pids.read_text().split()) if pids.exists() else ():
            try:
                os.killpg(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        time.sleep(1.0)
        drop()

    missing = subprocess.run(["sh", str(REPO / "docker" / "deploy.sh"), str(tmp_path / "nowhere.osm")], env=env,
                             capture_output=True, text=True)  # fmt: skip
    assert missing.returncode == 2 and missing.stderr.startswith("error: usage: docker/deploy.sh")
