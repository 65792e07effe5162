"""The requests a fleet sends most, served without FastAPI's per-request machinery.

A fleet's cars send a point a second each, and ask for routes and predictions; for such small requests the
middleware stack, the router and the dependency solver cost more than the handler (``benchmarks/api.py``
measures both paths). A router marks such a handler with ``fast_path``; ``HotPaths`` finds the marked routes
among the app's own routes, matches a request with Starlette's own path matching, and answers with the very
handler and the very dependencies (``deps.authenticate`` and a session), the request parsed by the handler's
own model, errors written by the same functions (``errors.api_problem``/``domain_problem``), behind the same
``RequestLimits`` and timed under the same route label — one hop to the thread pool, one transaction, and
nothing else. A request the model refuses is handed, unchanged, to the FastAPI app, so an invalid request gets
exactly the answer it always got (and, as there, a missing key is refused before the request is looked at).
"""

from __future__ import annotations

import inspect
import json
import logging
import time
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from fastapi import params
from fastapi.routing import APIRoute
from pydantic import BaseModel, ValidationError
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers, QueryParams
from starlette.responses import Response
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.deps import AppState, authenticate
from app.api.errors import ApiError, api_problem, database_problem, domain_problem, too_deep
from app.api.limits import RequestLimits, replay_body
from models.errors import ProcabError

log = logging.getLogger(__name__)

Handler = TypeVar("Handler", bound=Callable[..., Response])
#: the handler's attribute that ``fast_path`` sets
_MARK = "__procab_fast_path__"
#: the parameters every fast handler takes besides its path parameters and its request model
_DEPENDENCIES = ("state", "db", "who")


@dataclass(frozen=True)
class FastPath:
    """How the fast path calls a marked handler: its request ``model`` (from the body's JSON or, for
    ``source="query"``, the query string as FastAPI hands it to a query model: a repeated parameter's last
    value), the parameter that receives it, and reads to make before the caller's key (``prefetch``)."""

    model: type[BaseModel]
    source: str
    param: str
    prefetch: Callable[[Session, dict[str, Any]], None] | None = None

    def parse(self, scope: Scope, raw: bytes) -> BaseModel:
        """The request as the handler's model (raises ValueError / ValidationError: FastAPI answers)."""
        if self.source == "query":
            return self.model.model_validate(dict(QueryParams(scope["query_string"])))
        return self.model.model_validate(json.loads(raw))  # json's errors are ValueErrors


def fast_path(*, prefetch: Callable[[Session, dict[str, Any]], None] | None = None) -> Callable[[Handler], Handler]:
    """Marks a router's sync handler (below its ``@router.<method>``) for ``HotPaths``. The handler takes its
    path parameters, one pydantic model (its body, or its query with ``Query()``) and ``state``, ``db``,
    ``who``; anything else is refused here, at import."""

    def mark(handler: Handler) -> Handler:
        hints = typing.get_type_hints(handler, include_extras=True)
        found = []
        for name in inspect.signature(handler).parameters:
            hint = hints.get(name)
            metadata: Sequence[Any] = ()
            if typing.get_origin(hint) is typing.Annotated:
                hint, *metadata = typing.get_args(hint)
            if isinstance(hint, type) and issubclass(hint, BaseModel):
                source = "query" if any(isinstance(m, params.Query) for m in metadata) else "body"
                found.append(FastPath(hint, source, name, prefetch))
        if len(found) != 1 or inspect.iscoroutinefunction(handler):
            raise TypeError(f"{handler.__name__}: a fast path needs a sync handler with one request model")
        setattr(handler, _MARK, found[0])
        return handler

    return mark


@dataclass(frozen=True)
class HotRoute:
    """A marked route of the app: its method and path (the metrics label), the route itself and how to call
    its handler."""

    method: str
    path: str
    route: APIRoute
    fast: FastPath

    def serve(self, state: AppState, db: Session, who: Any, path_params: dict[str, Any], parsed: Any) -> Response:
        """The handler, called as FastAPI would call it."""
        return self.route.endpoint(**path_params, **{self.fast.param: parsed}, state=state, db=db, who=who)


def hot_routes(routes: Sequence[BaseRoute]) -> tuple[HotRoute, ...]:
    """The routes among ``routes`` whose handler ``fast_path`` marked."""
    found = []
    for route in routes:
        fast = getattr(getattr(route, "endpoint", None), _MARK, None)
        if not isinstance(route, APIRoute) or fast is None:
            continue
        expected = {fast.param, *_DEPENDENCIES, *route.param_convertors}
        taken = set(inspect.signature(route.endpoint).parameters)
        methods = route.methods or set()
        if taken != expected or len(methods) != 1:
            raise TypeError(f"{route.path}: a fast path's handler takes {sorted(expected)}, not {sorted(taken)}")
        found.append(HotRoute(next(iter(methods)), route.path, route, fast))
    return tuple(found)


#: the ASGI scope's key for the hot route found for it (``HotPaths`` matches each request once)
_FOUND = "procab.hot_route"


class HotPaths:
    """ASGI app for the hot routes; ``fallback`` (the FastAPI app) answers every other request, and those
    whose model refuses them."""

    def __init__(self, state: AppState, fallback: ASGIApp, limits: dict[str, Any], routes: Sequence[BaseRoute]) -> None:
        self.state, self.fallback = state, fallback
        self.routes = hot_routes(routes)
        self._limited = RequestLimits(self._handle, **limits)  # the same checks as every other request

    def find(self, scope: Scope) -> tuple[HotRoute, dict[str, Any]] | None:
        """The hot route ``scope`` asks for and its path's parameters (Starlette's matching), else None."""
        if scope["type"] != "http":
            return None
        for hot in self.routes:
            match, child = hot.route.matches(scope)
            if match == Match.FULL:
                return hot, child["path_params"]
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        found = self.find(scope)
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
            parsed = hot.fast.parse(scope, raw)
        except (ValueError, ValidationError):
            await self.fallback(scope, replay_body(raw, receive), send)  # the router's own answer to it
            return
        except RecursionError:  # JSON nested deeper than the parser goes
            await too_deep(scope["path"])(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500
        try:
            authorization = Headers(scope=scope).get("authorization")
            response = await run_in_threadpool(self._serve, hot, scope["path"], arguments, parsed, authorization)
            status = response.status_code
            await response(scope, receive, send)
        finally:
            self.state.metrics.requests.labels(hot.method, hot.path, str(status)).observe(time.perf_counter() - started)

    def _serve(
        self, hot: HotRoute, path: str, arguments: dict[str, Any], parsed: Any, authorization: str | None
    ) -> Response:
        """On the thread pool: the key, then the handler, in one session; errors as the app writes them."""
        state = self.state
        try:
            with state.factory() as db:
                if hot.fast.prefetch is not None:
                    hot.fast.prefetch(db, arguments)
                who = authenticate(state, db, authorization)  # and the handler, in one transaction
                return hot.serve(state, db, who, arguments, parsed)
        except ApiError as exc:
            return api_problem(exc, path)
        except ProcabError as exc:
            return domain_problem(exc, path)
        except Exception as exc:
            answer = database_problem(exc, path)
            if answer is not None:
                return answer
            log.exception("%s %s failed", hot.method, path)
            return Response("Internal Server Error", status_code=500, media_type="text/plain")
