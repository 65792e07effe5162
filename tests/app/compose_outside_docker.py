"""``docker compose`` played outside Docker, for testing ``docker/deploy.sh`` on a machine without a Docker
daemon: each service runs the image's entrypoint (docker/entrypoint.sh) with the command and environment
``docker/compose.yml`` gives it, on this machine's PostgreSQL.

Understands what deploy.sh calls: ``up -d [--wait] SERVICE…`` (``db`` is the test's own server and is
skipped; others start in the background, their pids appended to ``$SHIM_PIDS``; ``--wait`` waits for a
service's healthcheck, here its ``/readyz``) and ``run --rm [-v HOST:CONTAINER[:ro]] SERVICE [ARGS…]``
(ARGS, or the service's command, with CONTAINER paths mapped back to HOST). Settings: ``SHIM_DATABASE_URL``,
``SHIM_DATA_DIR``, ``SHIM_PORT``, ``SHIM_PIDS``."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import yaml

DOCKER = Path(__file__).resolve().parents[2] / "docker"


def _service(name: str) -> dict:
    return yaml.safe_load((DOCKER / "compose.yml").read_text())["services"][name]


def _environment(service: dict) -> dict[str, str]:
    env = {**os.environ, **{k: str(v) for k, v in (service.get("environment") or {}).items()}}
    env["PROCAB_DATABASE_URL"] = os.environ["SHIM_DATABASE_URL"]
    env["PROCAB_DATA_DIR"] = os.environ["SHIM_DATA_DIR"]
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"  # the venv's procab
    return env


def _local(args: list[str]) -> list[str]:
    """A service's command with the container's address and port made this machine's."""
    swap = {"0.0.0.0": "127.0.0.1", "8000": os.environ["SHIM_PORT"]}
    return [swap.get(arg, arg) for arg in args]


def up(args: list[str]) -> int:
    wait = "--wait" in args
    names = [a for a in args if not a.startswith("-")]
    for name in names:
        if name == "db":
            continue
        service = _service(name)
        process = subprocess.Popen(["sh", str(DOCKER / "entrypoint.sh"), *_local(service["command"])],
                                   env=_environment(service), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                   start_new_session=True)  # fmt: skip
        with open(os.environ["SHIM_PIDS"], "a") as pids:
            pids.write(f"{process.pid}\n")
        if wait and "healthcheck" in service:
            deadline = time.monotonic() + 180
            while True:
                try:
                    url = f"http://127.0.0.1:{os.environ['SHIM_PORT']}/readyz"
                    with urllib.request.urlopen(url, timeout=3):
                        break
                except OSError:
                    if process.poll() is not None or time.monotonic() > deadline:
                        print(f"service {name} did not become healthy", file=sys.stderr)
                        return 1
                    time.sleep(0.5)
    return 0


def run(args: list[str]) -> int:
    volumes: dict[str, str] = {}
    while args and args[0].startswith("-"):
        flag = args.pop(0)
        if flag == "-v":
            host, container = args.pop(0).split(":")[:2]
            volumes[container] = host
    name, rest = args[0], args[1:]
    service = _service(name)
    command = rest or list(service["command"])
    for container, host in volumes.items():
        command = [host + arg[len(container) :] if arg.startswith(container) else arg for arg in command]
    return subprocess.run(["sh", str(DOCKER / "entrypoint.sh"), *command], env=_environment(service)).returncode


def main(argv: list[str]) -> int:
    while argv and argv[0] == "-f":  # deploy.sh's default passes the compose file; this plays docker/compose.yml
        argv = argv[2:]
    verb, *args = argv
    return {"up": up, "run": run}[verb](args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
