"""Prometheus metrics of one API process: request latency, cache hit rates, solve times.

Each app has its own registry (tests build many apps). Under ``procab serve --workers N`` every worker
process reports its own figures at ``/metrics``.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable

from fastapi import FastAPI, Request, Response
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.0075, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Histogram(
            "procab_request_seconds",
            "HTTP request latency by route and status",
            ["method", "route", "status"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.cache = Counter(
            "procab_cache_lookups_total", "Predictor cache lookups", ["cache", "result"], registry=self.registry
        )
        self.solves = Histogram(
            "procab_solve_seconds",
            "Time in the numerical core: factorise, partition, route, destination",
            ["kind"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )

        self.cache_entries = Gauge(
            "procab_cache_entries", "Entries held by the predictor's solver caches", ["cache"], registry=self.registry
        )
        self.cache_bytes = Gauge(
            "procab_cache_bytes", "Memory held by the predictor's weighed caches", ["cache"], registry=self.registry
        )

    def watch_caches(self, sizes: Callable[[], dict[str, tuple[int, int]]]) -> None:
        """Report the caches' entries and bytes at every scrape."""

        def reading(name: str, which: int) -> Callable[[], float]:
            return lambda: float(sizes()[name][which])

        for name in sizes():
            self.cache_entries.labels(name).set_function(reading(name, 0))
            self.cache_bytes.labels(name).set_function(reading(name, 1))

    def cache_lookup(self, cache: str, hit: bool) -> None:
        self.cache.labels(cache, "hit" if hit else "miss").inc()

    def solve(self, kind: str, seconds: float) -> None:
        self.solves.labels(kind).observe(seconds)

    def exposition(self) -> Response:
        return Response(generate_latest(self.registry), media_type=CONTENT_TYPE_LATEST)

    def install(self, app: FastAPI) -> None:
        @app.middleware("http")
        async def measure(request: Request, call_next: Callable[[Request], Awaitable[Response]]) -> Response:
            started = time.perf_counter()
            response = await call_next(request)
            route = request.scope.get("route")
            path = getattr(route, "path", "unmatched")
            self.requests.labels(request.method, path, str(response.status_code)).observe(time.perf_counter() - started)
            return response
