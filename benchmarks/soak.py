"""A long run at a steady rate: two ``procab serve`` processes over one PostgreSQL database, the embedded demo.

Load, alternating between the two servers: ``--trips`` live trips each sending a point a second (the demo
drivers' stored trips replayed, each ended and stored when done, a new one started), two routes and one
prediction a second, and a retrain (``POST /v1/admin/retrain``) at 40 % of the run and every 30 minutes.
Sampled every ``--sample-s``: each server's resident memory and open file descriptors, the database's
connections, the interval's p50/p99 per kind of request, errors. At the end a plot (``--out``/soak.png) and the
verdict against these bounds:

- resident memory after warm-up (the first 20 % of the run, at most 10 minutes) grows by at most 5 %;
- the p99 over the last 20 % is within 1.5× of the p99 over the warm-up;
- no 5xx and no transport error; no lost point (each trip's acknowledged points are all on the server when
  it ends).

``python -m benchmarks.soak --hours 1`` (``--minutes 2``: CI's short version); ``--database URL`` a PostgreSQL
database to use (default: a new one on ``$PROCAB_TEST_PG_URL``'s server, dropped after).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from benchmarks.common import report
from benchmarks.servers import free_port, wait_until_ok

RSS_GROWTH = 0.05
P99_RATIO = 1.5
RETRAIN_EVERY_S = 1800.0


@dataclass
class Record:
    """Every answer: (monotonic time, kind, seconds, status; status 0 = transport error)."""

    answers: list[tuple[float, str, float, int]] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    acked: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, kind: str, seconds: float, status: int) -> None:
        with self.lock:
            self.answers.append((time.monotonic(), kind, seconds, status))


def _timed(record: Record, kind: str, call: Any, *args: Any, **kwargs: Any) -> httpx.Response | None:
    """``call(*args, **kwargs)`` timed and recorded as ``kind``."""
    started = time.perf_counter()
    try:
        response = call(*args, **kwargs)
    except httpx.TransportError:
        record.add(kind, time.perf_counter() - started, 0)
        return None
    record.add(kind, time.perf_counter() - started, response.status_code)
    return response


def _trips(base: str, key: str, user: str) -> list[list[list[float]]]:
    """The user's stored trips' timed points (what the live trips replay)."""
    headers = {"Authorization": f"Bearer {key}"}
    listed = httpx.get(f"{base}/v1/users/{user}/trips?limit=100", headers=headers, timeout=30).json()["trips"]
    out = []
    for trip in listed:
        body = httpx.get(f"{base}/v1/users/{user}/trips/{trip['trip_id']}", headers=headers, timeout=30).json()
        points = [p for p in body["coordinates"] if p[2] is not None]
        if len(points) >= 4:
            out.append(points)
    return out


def live_driver(bases: list[str], key: str, user: str, traces: list, record: Record, stop: threading.Event,
                seed: int) -> None:  # fmt: skip
    """One car: a stored trip replayed at a point a second, alternately on each server; ended and stored."""
    rng = np.random.default_rng(seed)
    headers = {"Authorization": f"Bearer {key}"}
    with httpx.Client(headers=headers, timeout=30) as http:
        turn = seed
        while not stop.is_set():
            points = traces[int(rng.integers(len(traces)))]
            created = _timed(record, "trip", http.post, f"{bases[turn % 2]}/v1/trips", json={"user_id": user})
            if created is None or created.status_code != 201:
                time.sleep(1.0)
                continue
            trip, acked, shift = created.json()["trip_id"], 0, time.time() - points[0][2]
            for seq, (lon, lat, t) in enumerate(points):
                if stop.is_set():
                    break
                turn += 1
                body = {"points": [{"seq": seq, "lon": lon, "lat": lat, "t": t + shift}]}
                answer = _timed(record, "point", http.post, f"{bases[turn % 2]}/v1/trips/{trip}/points", json=body)
                if answer is not None and answer.status_code == 200:
                    acked += 1
                time.sleep(1.0)
            state = http.get(f"{bases[turn % 2]}/v1/trips/{trip}")
            if state.status_code == 200 and state.json().get("points", 0) < acked:
                with record.lock:
                    record.lost.append(trip)
            with record.lock:
                record.acked += acked
            _timed(record, "end", http.post, f"{bases[turn % 2]}/v1/trips/{trip}/end", json={"keep": True})


def requests_loop(bases: list[str], key: str, user: str, traces: list, record: Record, stop: threading.Event) -> None:
    """Two routes and one prediction a second between the stored trips' ends, alternating servers."""
    rng = np.random.default_rng(7)
    headers = {"Authorization": f"Bearer {key}"}
    with httpx.Client(headers=headers, timeout=30) as http:
        k = 0
        while not stop.is_set():
            began = time.monotonic()
            for kind in ("route", "route", "prediction"):
                a, b = traces[int(rng.integers(len(traces)))], traces[int(rng.integers(len(traces)))]
                base = bases[k % 2]
                k += 1
                if kind == "route":
                    params = {"origin": f"{a[0][0]},{a[0][1]}", "destination": f"{b[-1][0]},{b[-1][1]}",
                              "user_id": user, "alternatives": 2}  # fmt: skip
                    _timed(record, "route", http.get, f"{base}/v1/routes", params=params)
                else:
                    body = {"user_id": user, "points": a[: max(2, len(a) // 2)]}
                    _timed(record, "prediction", http.post, f"{base}/v1/destinations/predict", json=body)
            time.sleep(max(0.0, 1.0 - (time.monotonic() - began)))


def fresh_database(base_url: str) -> tuple[str, Any]:
    """A new PostgreSQL database on ``base_url``'s server: (its URL, a function dropping it)."""
    import uuid

    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    name = f"procab_soak_{uuid.uuid4().hex[:10]}"
    admin = create_engine(base_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as connection:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return make_url(base_url).set(database=name).render_as_string(hide_password=False), drop


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=None)
    parser.add_argument("--minutes", type=float, default=None)
    parser.add_argument("--trips", type=int, default=8, help="live trips at once")
    parser.add_argument("--sample-s", type=float, default=None, help="default: a minute, 10 s for runs under 10 min")
    parser.add_argument("--database", default=None)
    parser.add_argument("--out", type=Path, default=Path("test-artifacts"))
    args = parser.parse_args(argv)
    seconds = 3600.0 * args.hours if args.hours else 60.0 * (args.minutes or 60.0)
    sample_s = args.sample_s or (60.0 if seconds >= 600 else 10.0)
    import psutil
    from sqlalchemy import create_engine, text

    drop = None
    url = args.database
    if url is None:
        base_url = os.environ.get("PROCAB_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
        url, drop = fresh_database(base_url)
    db_name = url.rsplit("/", 1)[-1].split("?")[0]
    monitor = create_engine(url)
    servers: list[subprocess.Popen] = []
    try:
        with tempfile.TemporaryDirectory(prefix="procab-soak-") as scratch:
            env = {**os.environ, "PROCAB_DATA_DIR": scratch, "PROCAB_DATABASE_URL": url,
                   "PROCAB_RATE_LIMIT_PER_S": "1e9", "PROCAB_RATE_LIMIT_BURST": "1e9"}  # fmt: skip
            run = [sys.executable, "-c", "from app.cli import main; main()"]
            subprocess.run([*run, "db", "upgrade"], env=env, check=True, capture_output=True)
            demo = subprocess.run([*run, "demo"], env=env, capture_output=True, text=True, timeout=900)
            if demo.returncode != 0:
                raise SystemExit(demo.stderr[-2000:])
            admin = re.search(r"An admin key:\s+(pk_\S+)", demo.stdout)
            client = re.search(r"client key for (\S+): (pk_\S+)", demo.stdout)
            if not admin or not client:
                raise SystemExit("the demo printed no keys")
            key, user = admin.group(1), client.group(1).rstrip(":")
            ports = [free_port(), free_port()]
            bases = [f"http://127.0.0.1:{p}" for p in ports]
            for port in ports:
                servers.append(subprocess.Popen([*run, "serve", "--port", str(port)], env=env,
                                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))  # fmt: skip
            for base, server in zip(bases, servers, strict=True):
                wait_until_ok(f"{base}/readyz", server, 300, poll_s=0.5)
            traces = _trips(bases[0], key, user)
            record, stop = Record(), threading.Event()
            workers = [threading.Thread(target=live_driver, args=(bases, key, user, traces, record, stop, i),
                                        daemon=True) for i in range(args.trips)]  # fmt: skip
            workers.append(threading.Thread(target=requests_loop, args=(bases, key, user, traces, record, stop),
                                            daemon=True))  # fmt: skip
            started = time.monotonic()
            for worker in workers:
                worker.start()
            samples: list[dict[str, Any]] = []
            next_retrain = started + 0.4 * seconds
            retrains = 0
            while time.monotonic() - started < seconds:
                time.sleep(min(sample_s, max(0.0, seconds - (time.monotonic() - started))))
                now = time.monotonic()
                if now >= next_retrain:
                    headers = {"Authorization": f"Bearer {key}"}
                    _timed(record, "retrain", httpx.post, f"{bases[retrains % 2]}/v1/admin/retrain", headers=headers)
                    retrains += 1
                    next_retrain = now + RETRAIN_EVERY_S
                processes = [psutil.Process(s.pid) for s in servers]
                with monitor.connect() as connection:
                    connections = connection.execute(
                        text("SELECT count(*) FROM pg_stat_activity WHERE datname = :d"), {"d": db_name}
                    ).scalar()
                with record.lock:
                    window = [a for a in record.answers if a[0] > now - sample_s]
                latencies = [s for _, kind, s, status in window if kind in ("point", "route", "prediction") and status]
                samples.append({
                    "t": now - started,
                    "rss_mb": [p.memory_info().rss / 2**20 for p in processes],
                    "fds": [p.num_fds() for p in processes],
                    "db_connections": int(connections or 0),
                    "p50_ms": 1e3 * float(np.percentile(latencies, 50)) if latencies else float("nan"),
                    "p99_ms": 1e3 * float(np.percentile(latencies, 99)) if latencies else float("nan"),
                    "requests": len(window),
                    "errors": sum(1 for a in window if a[3] == 0 or a[3] >= 500),
                })  # fmt: skip
                print(f"[{samples[-1]['t']:6.0f} s] rss {samples[-1]['rss_mb']} MB, fds {samples[-1]['fds']}, "
                      f"db {samples[-1]['db_connections']}, p50/p99 {samples[-1]['p50_ms']:.1f}/"
                      f"{samples[-1]['p99_ms']:.1f} ms, {samples[-1]['requests']} requests, "
                      f"{samples[-1]['errors']} errors", flush=True)  # fmt: skip
            stop.set()
            for worker in workers:
                worker.join(timeout=60)
    finally:
        for server in servers:
            server.send_signal(signal.SIGTERM)
        for server in servers:
            try:
                server.wait(timeout=30)
            except subprocess.TimeoutExpired:
                server.kill()
        monitor.dispose()
        if drop is not None:
            drop()
    verdict = judge(samples, record, seconds)
    args.out.mkdir(parents=True, exist_ok=True)
    plot(samples, seconds, args.out / "soak.png")
    (args.out / "soak.json").write_text(json.dumps({"samples": samples, "verdict": verdict}, indent=1))
    rows = [(name, str(value)) for name, value in verdict.items()]
    report(f"soak: {seconds / 60:.0f} min, {args.trips} live trips, two servers on PostgreSQL", rows)
    return verdict


def judge(samples: list[dict[str, Any]], record: Record, seconds: float) -> dict[str, Any]:
    warm = min(0.2 * seconds, 600.0)
    after = [s for s in samples if s["t"] >= warm]
    first = [a for a in record.answers if a[0] - record.answers[0][0] <= warm] if record.answers else []
    last = [a for a in record.answers if a[0] - record.answers[0][0] >= 0.8 * seconds] if record.answers else []

    def p99(answers: list[tuple[float, str, float, int]]) -> float:
        values = [s for _, kind, s, status in answers if kind in ("point", "route", "prediction") and status]
        return 1e3 * float(np.percentile(values, 99)) if values else float("nan")

    base_rss = np.array(after[0]["rss_mb"]) if after else np.array([np.nan])
    end_rss = np.array(samples[-1]["rss_mb"]) if samples else np.array([np.nan])
    growth = float(np.max(end_rss / base_rss - 1.0))
    errors = sum(1 for a in record.answers if a[3] == 0 or a[3] >= 500)
    by_kind: dict[str, int] = {}
    for _, kind, _, _ in record.answers:
        by_kind[kind] = by_kind.get(kind, 0) + 1
    p99_first, p99_last = p99(first), p99(last)
    ok = growth <= RSS_GROWTH and p99_last <= P99_RATIO * p99_first and errors == 0 and not record.lost
    return {
        "requests": by_kind,
        "rss growth after warm-up": f"{100 * growth:+.1f} % (bound {100 * RSS_GROWTH:.0f} %)",
        "p99 warm-up → last 20 %": f"{p99_first:.1f} → {p99_last:.1f} ms ({p99_last / p99_first:.2f}×, bound "
                                    f"{P99_RATIO:g}×)",
        "5xx and transport errors": errors,
        "acknowledged points · trips with a point lost": f"{record.acked} · {len(record.lost)}",
        "fds first → last": f"{samples[0]['fds']} → {samples[-1]['fds']}" if samples else "",
        "database connections first → last": f"{samples[0]['db_connections']} → {samples[-1]['db_connections']}"
        if samples else "",
        "verdict": "flat within the bounds" if ok else "NOT within the bounds",
    }  # fmt: skip


def plot(samples: list[dict[str, Any]], seconds: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.array([s["t"] for s in samples]) / 60.0
    figure, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    rss = np.array([s["rss_mb"] for s in samples])
    for k in range(rss.shape[1] if rss.ndim == 2 else 0):
        axes[0].plot(t, rss[:, k], label=f"server {k + 1}")
    axes[0].set_ylabel("RSS (MB)")
    axes[0].legend(loc="lower right")
    axes[1].plot(t, [s["p50_ms"] for s in samples], label="p50")
    axes[1].plot(t, [s["p99_ms"] for s in samples], label="p99")
    axes[1].set_ylabel("latency (ms)")
    axes[1].legend(loc="upper right")
    fds = np.array([s["fds"] for s in samples])
    for k in range(fds.shape[1] if fds.ndim == 2 else 0):
        axes[2].plot(t, fds[:, k], label=f"fds, server {k + 1}")
    axes[2].plot(t, [s["db_connections"] for s in samples], label="database connections")
    axes[2].legend(loc="lower right")
    axes[3].bar(t, [s["errors"] for s in samples], width=0.8 * (t[1] - t[0]) if len(t) > 1 else 0.1)
    axes[3].set_ylim(0, max([1, *(s["errors"] for s in samples)]))
    axes[3].set_ylabel("errors (5xx, transport)")
    axes[3].set_xlabel("minutes")
    for axis in axes:
        axis.axvline(min(0.2 * seconds, 600.0) / 60.0, color="grey", linestyle=":", linewidth=1)
    figure.suptitle("procab soak: two servers on PostgreSQL (dotted: end of warm-up)")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


if __name__ == "__main__":
    main()
