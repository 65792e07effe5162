"""The image's entrypoint (docker/entrypoint.sh), run outside Docker with the same commands the image runs,
and the compose file's shape."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from tests.conftest import REPO

ENTRYPOINT = REPO / "docker" / "entrypoint.sh"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _environment(data_dir: Path, port: int) -> dict[str, str]:
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"  # the venv's procab
    return {**os.environ, "PATH": path, "PROCAB_DATA_DIR": str(data_dir), "PROCAB_HOST": "127.0.0.1",
            "PROCAB_PORT": str(port)}  # fmt: skip


@pytest.mark.skipif(shutil.which("sh") is None, reason="the entrypoint is a POSIX shell script")
def test_with_no_command_the_image_builds_the_demo_once_and_serves_it(tmp_path):
    port = _free_port()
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
    yaml = pytest.importorskip("yaml", reason="PyYAML reads the compose file")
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
