"""Four 50 MB request bodies at once against ``procab serve``: the server's memory and ``/healthz``.

``python -m benchmarks.limits [--data-dir DIR]`` — without a deployment, the embedded demo is built in a
temporary directory first (``procab demo``, ~15 s). Two bodies carry a Content-Length, two are streamed
without one. Figures: resident memory of the server (all its processes) idle and at its peak, each body's
status, and ``/healthz`` latency from a separate ``curl`` process meanwhile (the baseline: the same
``/healthz`` before the bodies, measured in the same run).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np

from benchmarks.common import REPO, report

BODY_BYTES = 50_000_000


def _rss_mb(pid: int) -> float:
    children = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    total = 0
    for process in [pid, *map(int, children)]:
        try:
            total += int(Path(f"/proc/{process}/status").read_text().split("VmRSS:")[1].split()[0])
        except (OSError, IndexError, ValueError):
            pass
    return total / 1024.0


def _healthz_ms(base: str, count: int) -> list[float]:
    loop = f"for i in $(seq {count}); do curl -s -o /dev/null -w '%{{time_total}}\\n' {base}/healthz; sleep 0.01; done"
    out = subprocess.run(["bash", "-c", loop], capture_output=True, text=True).stdout
    return [1000.0 * float(x) for x in out.split()]


def run(data_dir: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    env = {**os.environ, "PROCAB_DATA_DIR": str(data_dir), "PROCAB_REQUIRE_AUTH": "false",
           "PROCAB_EMBEDDED_WORKER": "false"}  # fmt: skip
    server = subprocess.Popen(
        [sys.executable, "-c", "from app.cli import main; main()", "serve", "--port", str(port)],
        env=env, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(600):
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        time.sleep(1.0)
        baseline = _healthz_ms(base, 100)
        idle = _rss_mb(server.pid)
        body = b'{"user_id": "u", "points": [' + b"[-8.6, 41.1, 0.0]," * (BODY_BYTES // 18) + b"[-8.6, 41.1, 1.0]]}"

        def chunks() -> Iterator[bytes]:
            for i in range(0, len(body), 1 << 20):
                yield body[i : i + (1 << 20)]

        statuses: list[str] = []
        peak = [idle]
        done = threading.Event()

        def send(streamed: bool) -> None:
            try:
                response = httpx.post(
                    f"{base}/v1/destinations/predict",
                    content=chunks() if streamed else body,
                    headers={"content-type": "application/json"},
                    timeout=120,
                )
                statuses.append(str(response.status_code))
            except httpx.HTTPError as exc:  # the server may close a streamed upload it refused
                statuses.append(type(exc).__name__)

        def watch() -> None:
            while not done.is_set():
                peak[0] = max(peak[0], _rss_mb(server.pid))
                time.sleep(0.02)

        watcher = threading.Thread(target=watch)
        senders = [threading.Thread(target=send, args=(i % 2 == 1,)) for i in range(4)]
        watcher.start()
        probe: list[float] = []
        prober = threading.Thread(target=lambda: probe.extend(_healthz_ms(base, 300)))
        prober.start()
        for sender in senders:
            sender.start()
        for sender in senders:
            sender.join()
        prober.join()
        done.set()
        watcher.join()
    finally:
        os.killpg(server.pid, signal.SIGKILL)
        server.wait()
    report(
        "Four 50 MB bodies at once (procab serve)",
        [
            ("server memory, idle → peak", f"{idle:.0f} → {peak[0]:.0f} MB (+{peak[0] - idle:.0f} MB)"),
            ("statuses", ", ".join(statuses)),
            ("/healthz meanwhile", f"p50 {np.median(probe):.1f} ms  p99 {np.percentile(probe, 99):.1f} ms"),
            ("baseline: /healthz idle", f"p50 {np.median(baseline):.1f} ms  p99 {np.percentile(baseline, 99):.1f} ms"),
        ],
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", type=Path, help="a deployment (default: the demo, built in a temp dir)")
    args = parser.parse_args(argv)
    if args.data_dir is not None:
        run(args.data_dir)
        return
    with tempfile.TemporaryDirectory(prefix="procab-limits-") as tmp:
        subprocess.run(
            [sys.executable, "-c", "from app.cli import main; main()", "--data-dir", tmp, "demo"],
            cwd=REPO, check=True, stdout=subprocess.DEVNULL,
        )  # fmt: skip
        run(Path(tmp))


if __name__ == "__main__":
    main()
