"""The HTTP API: ``create_app()`` builds it (uvicorn: ``procab serve``, or ``app.api:create_app`` as a factory)."""

from __future__ import annotations

import gc
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import anyio.to_thread
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api import errors
from app.api.deps import AppState, document_security
from app.api.hot import HotPaths
from app.api.limits import RateLimiter, RequestLimits
from app.api.metrics import Metrics
from app.api.routers import admin, destinations, health, incidents, networks, routes, trips, users
from app.api.warm import warm_handlers
from app.db.engine import database_url, make_engine, session_factory
from app.memory import keep_freed_memory
from app.services.predictor import CacheLimits, Observers, Predictor
from app.services.warmup import Warmup
from app.settings import Settings, get_settings
from app.threads import single_threaded_blas
from app.web import pages

log = logging.getLogger(__name__)

API_VERSION = "1.0.0"
DESCRIPTION = """procab learns how people drive (maximum-entropy inverse optimal control) and predicts their
routes and destinations. Coordinates are [lon, lat]; distances metres; durations seconds; times epoch
seconds. Errors are RFC 9457 problem+json with a `code` (the Problem schema lists every one and its
meaning). Send `Authorization: Bearer KEY` (keys: `procab keys create`; the Authorize button here)."""


class ProcabAPI(FastAPI):
    """FastAPI, with the live-point updates, routes and predictions answered before its middleware stack
    (``app.api.hot``)."""

    hot: HotPaths | None = None
    #: in front of everything when browsers of other origins may call (``Settings.cors_origins``)
    cors: ASGIApp | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.cors is not None:
            await self.cors(scope, receive, send)
            return
        await self.dispatch(scope, receive, send)

    async def dispatch(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.hot is not None:  # it hands every request it does not serve to FastAPI
            await self.hot(scope, receive, send)
            return
        await super().__call__(scope, receive, send)


#: pooled connections beyond one per request thread (the app's own background work)
POOL_SPARE = 2


def create_app(settings: Settings | None = None) -> ProcabAPI:
    """The API over the configured database and data directory (the database must be migrated)."""
    settings = settings or get_settings()
    single_threaded_blas()  # requests run on a thread pool (and ``--workers`` processes): no BLAS threads too
    # Before any request thread allocates: freed arrays stay resident in one shared heap (``app.memory``).
    pretouch = settings.pretouch and keep_freed_memory()
    url = database_url(settings)
    # A connection for every request thread (and two for the rest): with SQLAlchemy's default five, the threads
    # past five opened a connection per request and closed it after (connect, SQLite's pragmas), a large share of
    # a request's CPU under live-trip load (benchmarks/api.py measures it).
    engine = make_engine(url, pool_size=settings.request_threads + POOL_SPARE)
    metrics = Metrics()
    cache_limits = CacheLimits(
        weights_memory_mb=settings.weights_cache_mb,
        networks_memory_mb=settings.networks_cache_mb,
        network_wait_s=settings.network_load_wait_s,
        live_memory_mb=settings.live_trips_cache_mb,
        pretouch=pretouch,
    )
    predictor = Predictor(settings.data_dir, cache_limits, Observers(metrics.cache_lookup, metrics.solve))
    metrics.watch_caches(predictor.cache_sizes)
    metrics.watch_gc()
    metrics.watch_database(engine)
    limiter = RateLimiter(settings.rate_limit_per_s, settings.rate_limit_burst)
    factory = session_factory(engine)
    # What start-up made (modules, the ORM, schemas, the networks: hundreds of thousands of objects) lives as long
    # as the process: frozen out of the collector's reach once the warm-up is done, a full collection no longer
    # walks it (a long pause, every time the objects kept since the last one pass a quarter of them, which a
    # live-trip load reaches within seconds) and only looks at what requests made since.
    warmup = Warmup(predictor, factory, on_done=gc.freeze, on_network=metrics.network_warmed)
    metrics.watch_startup(warmup, predictor.registry.networks)
    state = AppState(settings, factory, predictor, metrics, url, limiter, warmup)
    warmup.also = warm_handlers(state)  # the API layer's first calls too

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Requests' blocking work (database, model) runs on this many threads: past a few, more only queue on
        # the interpreter lock, and a request waits longer for the lock than it would in line for a thread.
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.request_threads
        # Networks load and warm in the background: /healthz answers at once, /readyz says how far it is.
        if settings.preload_networks:
            warmup.start()
        else:
            warmup.status.finished = True
            gc.freeze()
        yield
        log.info("stopping: background work is dropped")
        warmup.stop()
        predictor.shutdown()
        engine.dispose()
        gc.unfreeze()  # collectable again once the app goes (tests start many in one process)

    app = ProcabAPI(
        title="procab",
        version=API_VERSION,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served by app.web with local assets
        redoc_url=None,
    )
    app.state.procab = state
    errors.install(app)
    metrics.install(app)
    limits: dict[str, Any] = {
        "max_body_bytes": settings.max_body_bytes,
        "body_timeout_s": settings.body_timeout_s,
        "path_limits": {"/v1/match": settings.max_match_body_bytes},
    }
    app.add_middleware(RequestLimits, **limits)  # outermost: before any parsing
    routers = [module.router for module in (routes, destinations, trips, networks, users, admin, incidents, health)]
    for router in routers:
        app.include_router(router)
    # The routers' routes marked ``fast_path`` (their paths carry the routers' prefixes).
    app.hot = HotPaths(state, super(ProcabAPI, app).__call__, limits, [r for router in routers for r in router.routes])
    pages.install(app)
    if settings.cors_origins:  # the fast path's answers too: outside it
        app.cors = CORSMiddleware(
            app.dispatch, allow_origins=settings.cors_origins, allow_methods=["GET", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type"], expose_headers=["Location", "Retry-After", "ETag"],
            max_age=600,
        )  # fmt: skip

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            generated = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
            app.openapi_schema = document_security(errors.document_problems(generated))
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
