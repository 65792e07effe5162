"""A server with many networks, as an operator meets it: ``--networks`` small cities (1,000–3,000 segments each,
like one small map per map-matching track) registered in one database, then ``procab serve``:

- ``/healthz`` polled every 20 ms from the moment the process is spawned (its first answer, p50/p99 while the
  networks warm, and on the idle server afterwards: the baseline of the same run);
- ``/readyz`` polled until ready (the time from spawn, and per network);
- one ``POST /v1/match`` per network of a trace along a random drive on it (answered and matched);
- the server's resident memory and what ``/readyz`` reports the networks take;
- SIGTERM, and how long the process takes to exit.

``python -m benchmarks.many_networks [--networks 100] [--database URL]``
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np

from benchmarks.common import report
from benchmarks.servers import free_port


def build(data_dir: Path, url: str, count: int) -> tuple[str, list[list[list[float]]]]:
    """``count`` cities registered, an admin key, and a trace per city (a random drive, fixes every 5 s)."""
    from app.auth import new_key
    from app.catalog import register_current_network
    from app.db.engine import make_engine, session_factory, transaction
    from app.db.migrate import upgrade
    from app.io.artifacts import save_network
    from models.network.synthetic import synthetic_city

    upgrade(url)
    factory = session_factory(make_engine(url))
    rng = np.random.default_rng(2026)
    traces = []
    with transaction(factory) as session:
        for i in range(count):
            centre = (-8.6 + 0.05 * (i % 20), 41.0 + 0.05 * (i // 20))
            network, _ = synthetic_city(int(rng.integers(1000, 3000)), np.random.default_rng(i), centre=centre)
            save_network(data_dir, f"track-{i:03d}", network)
            register_current_network(session, data_dir, f"track-{i:03d}")
            segment, path = int(rng.integers(network.n_segments)), []
            for _ in range(40):
                path.append(segment)
                successors = network.successors(segment)
                segment = int(rng.choice(successors)) if successors.size else segment
            line = network.path_points(np.asarray(path, dtype=np.int64))[::3]
            noisy = line + rng.normal(0.0, 4e-5, line.shape)
            traces.append([[float(x), float(y), 1.8e9 + 5.0 * k] for k, (x, y) in enumerate(noisy)])
        key, _ = new_key(session, role="admin")
    return key, traces


class Poller(threading.Thread):
    """``GET /healthz`` every 20 ms: (seconds since spawn, latency or None when it did not answer in 2 s)."""

    def __init__(self, base: str, spawned: float) -> None:
        super().__init__(daemon=True)
        self.base, self.spawned = base, spawned
        self.samples: list[tuple[float, float | None]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            started = time.perf_counter()
            try:
                with urllib.request.urlopen(f"{self.base}/healthz", timeout=2) as answer:
                    answer.read()
                self.samples.append((started - self.spawned, time.perf_counter() - started))
            except (urllib.error.URLError, OSError):
                self.samples.append((started - self.spawned, None))
            time.sleep(0.02)


def _p(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--networks", type=int, default=100)
    parser.add_argument("--database", default=None, help="a database URL (default: SQLite in the scratch folder)")
    args = parser.parse_args(argv)
    import psutil

    with tempfile.TemporaryDirectory(prefix="procab-networks-") as scratch:
        data_dir = Path(scratch)
        url = args.database or f"sqlite:///{data_dir / 'procab.db'}"
        started = time.perf_counter()
        key, traces = build(data_dir, url, args.networks)
        built_s = time.perf_counter() - started
        port = free_port()
        base = f"http://127.0.0.1:{port}"
        spawned = time.perf_counter()
        server = subprocess.Popen(
            [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", str(data_dir), "--database", url,
             "serve", "--port", str(port)],
            env={**os.environ}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        poller = Poller(base, spawned)
        poller.start()
        try:
            ready_s = None
            while ready_s is None and time.perf_counter() - spawned < 600:
                try:
                    with urllib.request.urlopen(f"{base}/readyz", timeout=5) as answer:
                        ready_s = time.perf_counter() - spawned
                        checks = json.load(answer)["checks"]
                except (urllib.error.URLError, OSError):
                    time.sleep(0.5)
            if ready_s is None:
                raise SystemExit("not ready in 10 minutes")
            rss_ready = psutil.Process(server.pid).memory_info().rss
            matched, latencies = 0, []
            for i, trace in enumerate(traces):
                body = json.dumps({"network": f"track-{i:03d}", "points": trace}).encode()
                request = urllib.request.Request(f"{base}/v1/match", data=body, headers={
                    "Authorization": f"Bearer {key}", "Content-Type": "application/json"})  # fmt: skip
                began = time.perf_counter()
                try:
                    with urllib.request.urlopen(request, timeout=60) as answer:
                        found = json.load(answer)
                    matched += int(bool(found.get("segments")))
                except urllib.error.HTTPError:
                    pass
                latencies.append(time.perf_counter() - began)
            rss_after = psutil.Process(server.pid).memory_info().rss
            warm_end = ready_s
            idle_from = time.perf_counter() - spawned
            time.sleep(3.0)  # the idle server's /healthz: the baseline
        finally:
            poller.stop.set()
            poller.join(5)
            server.send_signal(signal.SIGTERM)
            term = time.perf_counter()
            try:
                server.wait(timeout=60)
            except subprocess.TimeoutExpired:
                server.kill()
            exit_s = time.perf_counter() - term
    answered = [(t, s) for t, s in poller.samples if s is not None]
    first = min((t + s for t, s in answered), default=float("nan"))
    during = [s for t, s in answered if t <= warm_end]
    idle = [s for t, s in answered if t >= idle_from]
    missed_after_first = sum(1 for t, s in poller.samples if s is None and t > first)
    rows = [
        ("networks (segments each)", f"{args.networks} (1,000–3,000); built and registered in {built_s:.1f} s"),
        ("/healthz first answer after spawn", f"{first:.2f} s"),
        ("/healthz while warming: p50 / p99 (n)", f"{1e3 * _p(during, 50):.1f} / {1e3 * _p(during, 99):.1f} ms "
                                                   f"({len(during)})"),
        ("/healthz idle (baseline): p50 / p99", f"{1e3 * _p(idle, 50):.1f} / {1e3 * _p(idle, 99):.1f} ms"),
        ("/healthz p99 warming / idle", f"{_p(during, 99) / _p(idle, 99):.1f}×"),
        ("/healthz unanswered after its first answer", str(missed_after_first)),
        ("/readyz ready after spawn", f"{ready_s:.1f} s ({1e3 * ready_s / args.networks:.0f} ms per network)"),
        ("networks loaded at ready", f"{len(checks.get('loaded', []))}; {checks.get('memory_mb')}"),
        ("POST /v1/match answered and matched", f"{matched} of {len(traces)}; p50 {1e3 * _p(latencies, 50):.1f} ms, "
                                                 f"p99 {1e3 * _p(latencies, 99):.1f} ms"),
        ("server RSS at ready / after matching", f"{rss_ready / 2**20:.0f} / {rss_after / 2**20:.0f} MB"),
        ("SIGTERM to exit", f"{exit_s:.2f} s"),
    ]  # fmt: skip
    report(f"{args.networks} networks in one procab serve", rows)


if __name__ == "__main__":
    main()
