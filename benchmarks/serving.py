"""Serving latency on Porto in process (the ASGI app through httpx in the same event loop, no network between):

- ``GET /v1/routes?profile=personalized`` for a taxi whose weights row is not cached (its first request),
  against the same request once cached, and against ``profile=fastest`` (the baselines, same run);
- ``POST /v1/destinations/predict`` (half of a real trip) for a cached user;
- a live trip's first point and its later points;
- memory per cached weights row.

Needs a deployment with trained weights: ``--data-dir DIR`` of one built with ``procab network import
porto.osm.pbf --name porto``, ``procab trips import … --format porto`` and ``procab train --network porto``;
without it, that is built first in a temporary directory (about 5 minutes). Requests come from the shared
trips' first and last GPS points, each taxi once.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import json
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import report, shared_data


def _deployment(data_dir: Path) -> None:
    """The Porto network, the shared trips and a full training in ``data_dir`` (through the CLI's code)."""
    from typer.testing import CliRunner

    from app.cli import cli

    osm, trips = shared_data("porto/porto.osm.pbf"), shared_data("porto/trips_2013-07-01.csv")
    assert osm is not None and trips is not None, "needs ../shared/data/porto"
    runner = CliRunner()
    for args in (
        ["network", "import", str(osm), "--name", "porto"],
        ["trips", "import", str(trips), "--network", "porto", "--format", "porto"],
        ["train", "--network", "porto"],
    ):
        started = time.perf_counter()
        result = runner.invoke(cli, ["--data-dir", str(data_dir), *args])
        assert result.exit_code == 0, result.output
        print(f"  built: procab {' '.join(args[:2])} ({time.perf_counter() - started:.0f} s)")


def _trips() -> dict[str, list[list[list[float]]]]:
    path = shared_data("porto/trips_2013-07-01.csv")
    assert path is not None
    by_taxi: dict[str, list[list[list[float]]]] = {}
    with path.open() as handle:
        for row in csv.DictReader(handle):
            points = json.loads(row["POLYLINE"])
            if len(points) >= 8:
                by_taxi.setdefault(row["TAXI_ID"], []).append(points)
    return by_taxi


def _ms(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1000.0, q))


def run(data_dir: Path, users: int, rounds: int) -> None:
    asyncio.run(_run(data_dir, users, rounds))


async def _run(data_dir: Path, users: int, rounds: int) -> None:
    import httpx

    from app.api import create_app
    from app.db.queries import list_weights
    from app.settings import Settings

    app = create_app(Settings(data_dir=data_dir, require_auth=False, embedded_worker=False))
    by_taxi = _trips()
    taxis = sorted(by_taxi)[:users]
    kinds = ("healthz", "cold", "cached", "fastest", "predict", "first", "later")
    timed: dict[str, list[float]] = {k: [] for k in kinds}
    rows_bytes: list[int] = []
    answered: list[str] = []

    def route_query(taxi: str, profile: str = "personalized") -> dict[str, str]:
        points = by_taxi[taxi][0]
        return {
            "origin": f"{points[0][0]},{points[0][1]}",
            "destination": f"{points[-1][0]},{points[-1][1]}",
            "user_id": taxi,
            "profile": profile,
        }

    async def timed_call(kind: str, method: Callable[..., Any], path: str, **kwargs: Any) -> Any:
        started = time.perf_counter()
        response = await method(path, **kwargs)
        if response.status_code == 200:
            timed[kind].append(time.perf_counter() - started)
        return response

    round_p99: list[float] = []
    # In process: the ASGI app in this event loop (its handlers on its thread pool), no sockets between.
    transport = httpx.ASGITransport(app=app)
    async with app.router.lifespan_context(app), httpx.AsyncClient(transport=transport, base_url="http://x") as client:
        predictor = app.state.procab.predictor
        for _ in range(200):
            await timed_call("healthz", client.get, "/healthz")
        warm = route_query(taxis[0])
        # the network's population row (warmed at startup), which must stay cached
        population = (await client.get("/v1/routes", params={**warm, "user_id": "benchmark-nobody"})).json()
        for round_ in range(rounds):
            # Each round starts with no user's row cached (as for users not seen for a while).
            with app.state.procab.factory() as db:
                rows = [w.id for w, _ in list_weights(db, limit=100_000) if w.id != population["weights"]["id"]]
            predictor.forget_user(rows, [])
            before = len(timed["cold"])
            for taxi in taxis:
                if (await timed_call("cold", client.get, "/v1/routes", params=route_query(taxi))).status_code != 200:
                    continue  # an end off the map
                if round_ == 0:
                    answered.append(taxi)
                await timed_call("cached", client.get, "/v1/routes", params=route_query(taxi))
                await timed_call("fastest", client.get, "/v1/routes", params=route_query(taxi, "fastest"))
                rows_bytes.append(predictor.registry._weights.nbytes // max(len(predictor.registry._weights), 1))
            round_p99.append(_ms(timed["cold"][before:], 99))
        still_cached = answered[max(0, len(answered) - len(predictor.registry._weights) + 1) :]  # the most recent rows
        for taxi in reversed(still_cached):
            points = by_taxi[taxi][0]
            half = points[: max(2, len(points) // 2)]
            body = {"user_id": taxi, "points": [[x, y, 1.4e9 + 15.0 * i] for i, (x, y) in enumerate(half)]}
            await timed_call("predict", client.post, "/v1/destinations/predict", json=body)
            trip = (await client.post("/v1/trips", json={"user_id": taxi})).json()["trip_id"]
            for i, (x, y) in enumerate(points[:5]):
                point = {"points": [{"seq": i, "lon": x, "lat": y, "t": 1.4e9 + 15.0 * i}]}
                await timed_call("first" if i == 0 else "later", client.post, f"/v1/trips/{trip}/points", json=point)
    cold, cached = timed["cold"], timed["cached"]
    rows = [
        (
            "personalized, weights not cached",
            f"p50 {_ms(cold, 50):.1f} ms  p99 {_ms(cold, 99):.1f} ms  ({len(cold)} requests: {len(answered)} taxis "
            f"× {rounds} rounds, each a row's first request)",
        ),
        ("  p99 of each round", "  ".join(f"{p:.1f}" for p in round_p99) + f" ms (median {np.median(round_p99):.1f})"),
        ("baseline: the same, cached", f"p50 {_ms(cached, 50):.1f} ms  p99 {_ms(cached, 99):.1f} ms"),
        (
            "baseline: profile=fastest",
            f"p50 {_ms(timed['fastest'], 50):.1f} ms  p99 {_ms(timed['fastest'], 99):.1f} ms",
        ),
        (
            "ratio not cached / cached",
            f"p50 {_ms(cold, 50) / _ms(cached, 50):.2f}x  p99 {_ms(cold, 99) / _ms(cached, 99):.2f}x",
        ),
        (
            "destinations/predict, cached user",
            f"p50 {_ms(timed['predict'], 50):.1f} ms  p99 {_ms(timed['predict'], 99):.1f} ms",
        ),
        ("live trip, first point", f"p50 {_ms(timed['first'], 50):.1f} ms  p99 {_ms(timed['first'], 99):.1f} ms"),
        ("live trip, later points", f"p50 {_ms(timed['later'], 50):.1f} ms  p99 {_ms(timed['later'], 99):.1f} ms"),
        ("floor: GET /healthz", f"p50 {_ms(timed['healthz'], 50):.1f} ms  p99 {_ms(timed['healthz'], 99):.1f} ms"),
        ("memory per cached weights row", f"{np.median(rows_bytes) / 2**20:.2f} MB"),
    ]
    report("Serving on Porto, in process", rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-dir", type=Path, help="a deployment with the Porto network and trained weights")
    parser.add_argument("--users", type=int, default=400, help="taxis to ask for (each one's first request)")
    parser.add_argument("--rounds", type=int, default=3, help="passes over the taxis, each from an empty cache")
    args = parser.parse_args(argv)
    if args.data_dir is not None:
        run(args.data_dir, args.users, args.rounds)
        return
    with tempfile.TemporaryDirectory(prefix="procab-serving-") as tmp:
        _deployment(Path(tmp))
        run(Path(tmp), args.users, args.rounds)


if __name__ == "__main__":
    main()
