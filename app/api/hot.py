"""The live-point update (``POST /v1/trips/{trip_id}/points``) served without FastAPI's per-request machinery.

A fleet's cars send one request a second each: it is the request the server answers most, and most of its
cost was outside the handler. Measured on this machine (one worker, sequential updates, server CPU from
``/proc``; py-spy): of ~7.5 ms of CPU per update, ~1.8 ms ran on the event loop in Starlette's and FastAPI's
middleware, routing, dependency solver and body parsing, and more on the thread pool in the dependency
wrappers — for a request whose dependencies are always the same three.

``HotPoints`` answers it with the very handler the router documents (``trips.add_points``) and the very
dependencies (``deps.authenticate`` and a session), the body parsed by the same model (``LivePointsIn``), errors
written by the same functions (``errors.api_problem``/``domain_problem``), behind the same ``RequestLimits``
and timed under the same route label — one hop to the thread pool and nothing else. A body the model
refuses is handed, unchanged, to the FastAPI app, so an invalid request gets exactly the answer it always
got (and, as there, a missing key is refused before the body is looked at).
"""

from __future__ import annotations

import json
import logging
import time
from typing import Any

from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.responses import Response
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.deps import AppState, authenticate
from app.api.errors import ApiError, api_problem, domain_problem
from app.api.limits import RequestLimits, replay_body
from app.api.routers import trips
from app.api.schemas import LivePointsIn
from app.db import queries
from models.errors import ProcabError

log = logging.getLogger(__name__)

_PREFIX, _SUFFIX = trips.router.prefix + "/", "/points"
ROUTE = _PREFIX + "{trip_id}" + _SUFFIX  # the router's path: the metrics label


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


class HotPoints:
    """ASGI app for the live-point update; ``fallback`` (the FastAPI app) answers what it does not."""

    def __init__(self, state: AppState, fallback: ASGIApp, limits: dict[str, Any]) -> None:
        self.state, self.fallback = state, fallback
        self._limited = RequestLimits(self._handle, **limits)  # the same checks as every other request

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        await self._limited(scope, receive, send)

    async def _handle(self, scope: Scope, receive: Receive, send: Send) -> None:
        message = await receive()  # RequestLimits hands the whole body over in one message
        raw = message.get("body", b"")
        try:
            body = LivePointsIn.model_validate(json.loads(raw))
        except (ValueError, ValidationError):  # json's errors are ValueErrors
            await self.fallback(scope, replay_body(raw, receive), send)  # the router's own answer to it
            return
        started = time.perf_counter()
        status = 500
        try:
            path, trip_id = scope["path"], trip_of(scope)
            assert trip_id is not None  # only such requests are sent here
            authorization = Headers(scope=scope).get("authorization")
            response = await run_in_threadpool(self._serve, path, trip_id, body, authorization)
            status = response.status_code
            await response(scope, receive, send)
        finally:
            self.state.metrics.requests.labels("POST", ROUTE, str(status)).observe(time.perf_counter() - started)

    def _serve(self, path: str, trip_id: str, body: LivePointsIn, authorization: str | None) -> Response:
        """On the thread pool: the key, then the handler, in one session; errors as the app writes them."""
        state = self.state
        try:
            with state.factory() as db:
                queries.prefetch_live_trip(db, trip_id=trip_id)  # the serving counter and the trip: one read
                who = authenticate(state, db, authorization)  # and the handler, in one transaction
                return trips.add_points(trip_id, body, state, db, who)
        except ApiError as exc:
            return api_problem(exc, path)
        except ProcabError as exc:
            return domain_problem(exc, path)
        except Exception:
            log.exception("POST %s failed", path)
            return Response("Internal Server Error", status_code=500, media_type="text/plain")
