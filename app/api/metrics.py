"""Prometheus metrics of one API process: request latency, cache hit rates, solve times.

Each app has its own registry (tests build many apps). Under ``procab serve --workers N`` every worker
process reports its own figures at ``/metrics``.
"""

from __future__ import annotations

import gc
import os
import time
import weakref
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, Response
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from sqlalchemy import Engine, event
from starlette.types import ASGIApp, Message, Receive, Scope, Send

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.0075, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = self._latency(
            "procab_request_seconds", "HTTP request latency by route and status", "method", "route", "status"
        )
        self.cache = Counter(
            "procab_cache_lookups_total", "Predictor cache lookups", ["cache", "result"], registry=self.registry
        )
        self.solves = self._latency(
            "procab_solve_seconds", "Time in the numerical core: factorise, partition, route, destination", "kind"
        )
        self.stages = self._latency(
            "procab_stage_seconds",
            "Server-side time per stage of a request: auth (the key and the rate limit), db (each SQL statement)",
            "stage",
        )
        self.gc_pauses = self._latency(
            "procab_gc_seconds",
            "Pauses of Python's cyclic garbage collector, by generation (every thread waits for them)",
            "generation",
        )
        self.process = Gauge("procab_process", "This API process (one per worker)", ["pid"], registry=self.registry)
        self.process.labels(str(os.getpid())).set(1)

        self.cache_entries = Gauge(
            "procab_cache_entries", "Entries held by the predictor's solver caches", ["cache"], registry=self.registry
        )
        self.cache_bytes = Gauge(
            "procab_cache_bytes", "Memory held by the predictor's weighed caches", ["cache"], registry=self.registry
        )
        self.warmup = Gauge(
            "procab_warmup_networks", "Start-up's networks: total, done, skipped (over the memory cap), failed",
            ["state"], registry=self.registry,
        )  # fmt: skip
        self.warmup_finished = Gauge(
            "procab_warmup_finished", "1 once start-up's background warm-up is over", registry=self.registry
        )
        self.network_warmup = Histogram(
            "procab_network_warmup_seconds", "Loading and warming one network at start-up",
            buckets=(0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0), registry=self.registry,
        )  # fmt: skip
        self.network_pool = Gauge(
            "procab_networks", "Networks of this process: loaded, loading; evicted and refused since start",
            ["state"], registry=self.registry,
        )  # fmt: skip

    def _latency(self, name: str, meaning: str, *labels: str) -> Histogram:
        """A histogram of seconds in this registry, on the latency buckets."""
        return Histogram(name, meaning, labels, buckets=LATENCY_BUCKETS, registry=self.registry)

    def network_warmed(self, name: str, seconds: float) -> None:
        """A network loaded and warmed at start-up, in ``seconds``."""
        self.network_warmup.observe(seconds)

    def watch_startup(self, warmup: Any, pool: Any) -> None:
        """Report the start-up's progress (``app.services.warmup``) and the network pool's (``app.services.
        networks``) at every scrape."""
        status = warmup.status
        readings = {
            "total": lambda: float(status.total),
            "done": lambda: float(status.done),
            "skipped": lambda: float(len(status.skipped)),
            "failed": lambda: float(len(status.failed)),
        }
        for name, read in readings.items():
            self.warmup.labels(name).set_function(read)
        self.warmup_finished.set_function(lambda: float(status.finished))
        self.network_pool.labels("loaded").set_function(lambda: float(len(pool.status().loaded)))
        self.network_pool.labels("loading").set_function(lambda: float(len(pool.status().loading)))
        self.network_pool.labels("evicted").set_function(lambda: float(pool.evictions))
        self.network_pool.labels("refused").set_function(lambda: float(pool.refusals))

    def watch_gc(self) -> None:
        """Observe every collection's pause (the callback goes when these metrics do)."""
        me = weakref.ref(self)
        started: list[float] = []

        def callback(phase: str, info: dict[str, int]) -> None:
            metrics = me()
            if metrics is None:
                gc.callbacks.remove(callback)
                return
            if phase == "start":
                started.append(time.perf_counter())
            elif started:
                metrics.gc_pauses.labels(str(info["generation"])).observe(time.perf_counter() - started.pop())

        gc.callbacks.append(callback)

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

    def stage(self, stage: str, seconds: float) -> None:
        self.stages.labels(stage).observe(seconds)

    def watch_database(self, engine: Engine) -> None:
        """Time every SQL statement the engine runs (stage "db")."""

        @event.listens_for(engine, "before_cursor_execute")
        def before(conn: Any, cursor: Any, statement: Any, parameters: Any, context: Any, executemany: Any) -> None:
            conn.info.setdefault("procab_started", []).append(time.perf_counter())

        @event.listens_for(engine, "after_cursor_execute")
        def after(conn: Any, cursor: Any, statement: Any, parameters: Any, context: Any, executemany: Any) -> None:
            started = conn.info["procab_started"].pop()
            self.stages.labels("db").observe(time.perf_counter() - started)

    def exposition(self) -> Response:
        return Response(generate_latest(self.registry), media_type=CONTENT_TYPE_LATEST)

    def install(self, app: FastAPI) -> None:
        """Time every request by route and status: a plain ASGI middleware (Starlette's ``BaseHTTPMiddleware``
        runs each request in a task group of its own, a measurable share of a live-point update)."""
        app.add_middleware(_Timing, metrics=self)


class _Timing:
    """ASGI middleware observing ``procab_request_seconds`` when a response has been sent."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = {"code": 500}

        async def sending(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", "unmatched")
            self.metrics.requests.labels(scope["method"], path, str(status["code"])).observe(
                time.perf_counter() - started
            )
