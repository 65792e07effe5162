"""Start-up as an operator meets it: how long ``procab serve`` takes to answer ``/healthz`` and to say ready
on ``/readyz``, and what the first route, prediction and live point cost after ready against their warm medians.

On the embedded demo (``procab demo`` into a temporary data directory, or ``--data-dir`` of one already built)
with the demo's client key: ``--starts`` fresh server processes, each polled from the moment it is spawned;
after ready, one route, one prediction and one live trip's first point (the first calls), then ``--repeats``
more of each (the warm median). The verdict: every first call within 3× its warm median.

``python -m benchmarks.startup [--starts 3] [--repeats 15] [--data-dir DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from benchmarks.common import report
from benchmarks.servers import free_port, wait_until_ok

FIRST_WITHIN = 3.0


def _procab(*args: str, env: dict[str, str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", "from app.cli import main; main()", *args], env=env, text=True,
                          **kwargs)  # fmt: skip


def _call(url: str, key: str, body: Any = None) -> float:
    """Seconds for one request (its status must be 2xx)."""
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, headers={"Authorization": f"Bearer {key}",
                                                               "Content-Type": "application/json"})  # fmt: skip
    started = time.perf_counter()
    with urllib.request.urlopen(request, timeout=120) as answer:
        answer.read()
    return time.perf_counter() - started


def one_start(data_dir: Path, key: str, user: str, example: dict[str, Any], repeats: int) -> dict[str, Any]:
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**os.environ, "PROCAB_DATA_DIR": str(data_dir)}
    spawned = time.perf_counter()
    server = subprocess.Popen([sys.executable, "-c", "from app.cli import main; main()", "serve", "--port", str(port)],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        wait_until_ok(f"{base}/healthz", server, 120, poll_s=0.05)
        healthz = time.perf_counter() - spawned
        wait_until_ok(f"{base}/readyz", server, 600, poll_s=0.05)
        ready = time.perf_counter() - spawned
        route_url = f"{base}/v1/routes?{example['route']}"
        predict = {"user_id": user, "points": example["points"]}

        def live_point() -> float:
            request = urllib.request.Request(f"{base}/v1/trips", data=json.dumps({"user_id": user}).encode(),
                                             headers={"Authorization": f"Bearer {key}",
                                                      "Content-Type": "application/json"})  # fmt: skip
            with urllib.request.urlopen(request, timeout=60) as answer:
                trip = json.load(answer)["trip_id"]
            points = [{"seq": i, "lon": p[0], "lat": p[1], "t": p[2]} for i, p in enumerate(example["points"][:3])]
            return _call(f"{base}/v1/trips/{trip}/points", key, {"points": points})

        calls = {
            "route": lambda: _call(route_url, key),
            "prediction": lambda: _call(f"{base}/v1/destinations/predict", key, predict),
            "live point": live_point,
        }
        first = {name: call() for name, call in calls.items()}
        warm = {name: statistics.median(call() for _ in range(repeats)) for name, call in calls.items()}
        return {"healthz_s": healthz, "ready_s": ready, "first": first, "warm": warm}
    finally:
        server.terminate()
        server.wait(timeout=30)


def example_of(output: str, data_dir: Path) -> tuple[str, str, dict[str, Any]]:
    """The demo's client key, its user and a route and a trace from what it printed and stored."""
    key = re.search(r"client key for (\S+): (pk_\S+)", output)
    route = re.search(r"/v1/routes\?(\S+?)'", output)
    if not key or not route:
        raise RuntimeError("the demo's output has no client key or example route")
    origin = [float(v) for v in re.search(r"origin=([-\d.]+),([-\d.]+)", route.group(1)).groups()]  # type: ignore[union-attr]
    destination = [float(v) for v in re.search(r"destination=([-\d.]+),([-\d.]+)", route.group(1)).groups()]  # type: ignore[union-attr]
    points = [[origin[0] + (destination[0] - origin[0]) * f, origin[1] + (destination[1] - origin[1]) * f,
               1.8e9 + 30 * k] for k, f in enumerate((0.0, 0.02, 0.04))]  # fmt: skip
    user = key.group(1).rstrip(":")
    return key.group(2), user, {"route": route.group(1), "points": points}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--data-dir", type=Path, default=None, help="a data directory the demo was built in")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="procab-startup-") as scratch:
        data_dir = args.data_dir or Path(scratch)
        env = {**os.environ, "PROCAB_DATA_DIR": str(data_dir)}
        demo = _procab("demo", env=env, capture_output=True, timeout=900)
        if demo.returncode != 0:
            raise SystemExit(demo.stderr[-2000:])
        key, user, example = example_of(demo.stdout, data_dir)
        runs = [one_start(data_dir, key, user, example, args.repeats) for _ in range(args.starts)]
    rows = [("/healthz answers after (median)", f"{statistics.median(r['healthz_s'] for r in runs):.2f} s"),
            ("/readyz ready after (median)", f"{statistics.median(r['ready_s'] for r in runs):.2f} s")]  # fmt: skip
    worst = 0.0
    for name in ("route", "prediction", "live point"):
        first = statistics.median(r["first"][name] for r in runs)
        warm = statistics.median(r["warm"][name] for r in runs)
        ratio = max(r["first"][name] / r["warm"][name] for r in runs)
        worst = max(worst, ratio)
        rows.append((f"first {name} / warm p50 (median, worst ratio)",
                     f"{1e3 * first:.1f} / {1e3 * warm:.1f} ms ({ratio:.1f}×)"))  # fmt: skip
    verdict = "within" if worst <= FIRST_WITHIN else "NOT within"
    rows.append(("verdict", f"every first call {verdict} {FIRST_WITHIN:g}× its warm median (worst {worst:.1f}×)"))
    report(f"start-up, {args.starts} starts of procab serve on the demo", rows)


if __name__ == "__main__":
    main()
