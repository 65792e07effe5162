"""The requests a fleet sends most, served without FastAPI's per-request machinery: the live-point update
(``POST /v1/trips/{trip_id}/points``), routes (``GET /v1/routes``) and destination predictions
(``POST /v1/destinations/predict``).

A fleet's cars send a point a second each, and ask for routes and predictions: most of these requests' cost
was outside their handlers. Measured on this machine (one worker, sequential requests, server CPU from
``/proc``; py-spy): of ~7.5 ms of CPU per point update, ~1.8 ms ran on the event loop in Starlette's and
FastAPI's middleware, routing, dependency solver and body parsing, and more on the thread pool in the
dependency wrappers; of a route's ~5.5 ms, the handler was ~1 ms and FastAPI's dependency solver alone half
of the event loop's share (the query's twelve parameters, the key check's own hop to the thread pool, the
session's generator) — for requests whose dependencies are always the same three.

``HotPaths`` answers each with the very handler the router documents and the very dependencies
(``deps.authenticate`` and a session), the request parsed by the same model (``LivePointsIn``,
``RoutesQuery``, ``PredictIn``), errors written by the same functions (``errors.api_problem``/
``domain_problem``), behind the same ``RequestLimits`` and timed under the same route label — one hop to the
thread pool, one transaction, and nothing else. A request the model refuses is handed, unchanged, to the
FastAPI app, so an invalid request gets exactly the answer it always got (and, as there, a missing key is
refused before the request is looked at).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ValidationError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers, QueryParams
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.deps import AppState, Caller, authenticate
from app.api.errors import ApiError, api_problem, domain_problem
from app.api.limits import RequestLimits, replay_body
from app.api.routers import destinations, trips
from app.api.routers import routes as routes_router
from app.api.routers.routes import RoutesQuery
from app.api.schemas import LivePointsIn, PredictIn
from app.db import queries
from models.errors import ProcabError

log = logging.getLogger(__name__)

_PREFIX, _SUFFIX = trips.router.prefix + "/", "/points"


def trip_of(scope: Scope) -> str | None:
    """The trip id when ``scope`` is ``POST /v1/trips/{trip_id}/points`` (as the router matches it: one
    non-empty path segment), else None."""
    if scope["type"] != "http" or scope.get("method") != "POST":
        return None
    path: str = scope.get("path", "")
    if not (path.startswith(_PREFIX) and path.endswith(_SUFFIX)):
        return None
    trip_id = path[len(_PREFIX) : -len(_SUFFIX)]
    return trip_id if trip_id and "/" not in trip_id else None


def _json_body(model: type[BaseModel]) -> Callable[[Scope, bytes], Any]:
    def parse(scope: Scope, raw: bytes) -> Any:
        return model.model_validate(json.loads(raw))  # json's errors are ValueErrors

    return parse


def _query(scope: Scope, raw: bytes) -> RoutesQuery:
    """The query string as FastAPI hands it to a query model: a repeated parameter's last value."""
    return RoutesQuery.model_validate(dict(QueryParams(scope["query_string"])))


@dataclass(frozen=True)
class HotRoute:
    """An endpoint on the hot path: the router's method and path (the metrics label), its request's model,
    and its handler called as FastAPI would call it."""

    method: str
    route: str
    parse: Callable[[Scope, bytes], Any]  # raises ValueError / ValidationError: FastAPI answers
    serve: Callable[[AppState, Session, Caller, tuple[str, ...], Any], Response]
    #: the path's parameters when ``scope`` asks for this route, else None; by default the path must be
    #: ``route`` itself (no parameters)
    arguments: Callable[[Scope], tuple[str, ...] | None] | None = None
    prefetch: Callable[[Session, tuple[str, ...]], None] | None = None  # reads made with the counter's

    def match(self, scope: Scope) -> tuple[str, ...] | None:
        if self.arguments is not None:
            return self.arguments(scope)
        return () if scope.get("method") == self.method and scope.get("path") == self.route else None


def _trip_arguments(scope: Scope) -> tuple[str, ...] | None:
    trip_id = trip_of(scope)
    return None if trip_id is None else (trip_id,)


HOT_ROUTES = (
    HotRoute(
        "POST",
        _PREFIX + "{trip_id}" + _SUFFIX,
        _json_body(LivePointsIn),
        lambda state, db, who, args, body: trips.add_points(args[0], body, state, db, who),
        arguments=_trip_arguments,
        prefetch=lambda db, args: queries.prefetch_live_trip(db, trip_id=args[0]),  # the counter and the trip
    ),
    HotRoute(
        "GET",
        routes_router.router.prefix + "/routes",
        _query,
        lambda state, db, who, args, query: routes_router.routes(query, state, db, who),
    ),
    HotRoute(
        "POST",
        destinations.router.prefix + "/destinations/predict",
        _json_body(PredictIn),
        lambda state, db, who, args, body: destinations.predict(body, state, db, who),
    ),
)

#: the ASGI scope's key for the hot route found for it (``HotPaths`` matches each request once)
_FOUND = "procab.hot_route"


def hot_route(scope: Scope) -> tuple[HotRoute, tuple[str, ...]] | None:
    """The hot route ``scope`` asks for and its path's parameters, else None."""
    if scope["type"] != "http":
        return None
    for hot in HOT_ROUTES:
        found = hot.match(scope)
        if found is not None:
            return hot, found
    return None


class HotPaths:
    """ASGI app for the hot routes; ``fallback`` (the FastAPI app) answers every other request, and those
    whose model refuses them."""

    def __init__(self, state: AppState, fallback: ASGIApp, limits: dict[str, Any]) -> None:
        self.state, self.fallback = state, fallback
        self._limited = RequestLimits(self._handle, **limits)  # the same checks as every other request

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        found = hot_route(scope)
        if found is None:
            await self.fallback(scope, receive, send)
            return
        scope[_FOUND] = found
        await self._limited(scope, receive, send)

    async def _handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        hot, arguments = scope[_FOUND]
        message = await receive()  # RequestLimits hands the whole body over in one message
        raw = message.get("body", b"")
        try:
            parsed = hot.parse(scope, raw)
        except (ValueError, ValidationError):
            await self.fallback(scope, replay_body(raw, receive), send)  # the router's own answer to it
            return
        started = time.perf_counter()
        status = 500
        try:
            authorization = Headers(scope=scope).get("authorization")
            response = await run_in_threadpool(self._serve, hot, scope["path"], arguments, parsed, authorization)
            status = response.status_code
            await response(scope, receive, send)
        finally:
            self.state.metrics.requests.labels(hot.method, hot.route, str(status)).observe(
                time.perf_counter() - started
            )

    def _serve(
        self, hot: HotRoute, path: str, arguments: tuple[str, ...], parsed: Any, authorization: str | None
    ) -> Response:
        """On the thread pool: the key, then the handler, in one session; errors as the app writes them."""
        state = self.state
        try:
            with state.factory() as db:
                if hot.prefetch is not None:
                    hot.prefetch(db, arguments)
                who = authenticate(state, db, authorization)  # and the handler, in one transaction
                return hot.serve(state, db, who, arguments, parsed)
        except ApiError as exc:
            return api_problem(exc, path)
        except ProcabError as exc:
            return domain_problem(exc, path)
        except Exception:
            log.exception("%s %s failed", hot.method, path)
            return Response("Internal Server Error", status_code=500, media_type="text/plain")
