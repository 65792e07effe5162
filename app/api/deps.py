"""Dependencies of the handlers: the app state, a request-scoped session, the caller's key.

FastAPI runs a sync dependency on the thread pool, one hop each, and a live-point update had five of them:
those that do no I/O are ``async`` (opening a session touches nothing; closing one returns its connection,
which never waits). ``caller`` stays sync: it checks a connection out of the pool, which waits when the pool
is empty — on the event loop that wait would stop the requests that hold them."""

from __future__ import annotations

import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Header, Request
from sqlalchemy.orm import Session, sessionmaker

from app.api.errors import forbidden, too_many, unauthorized
from app.api.limits import RateLimiter
from app.api.metrics import Metrics
from app.auth import digest_of
from app.db import queries
from app.services.predictor import Predictor
from app.services.warmup import Warmup
from app.settings import Settings


@dataclass
class AppState:
    settings: Settings
    factory: sessionmaker[Session]
    predictor: Predictor
    metrics: Metrics
    database_url: str
    limiter: RateLimiter
    warmup: Warmup


async def app_state(request: Request) -> AppState:
    state = request.app.state.procab
    assert isinstance(state, AppState)
    return state


StateDep = Annotated[AppState, Depends(app_state)]


async def session(state: StateDep) -> AsyncIterator[Session]:
    """One session per request; handlers commit what they store, everything else is rolled back. Opening
    one touches nothing; closing one after a commit returns nothing to the pool."""
    with state.factory() as db:
        yield db


SessionDep = Annotated[Session, Depends(session)]


@dataclass(frozen=True)
class Caller:
    key_id: int | None
    role: str  # "admin" or "client"
    user: str | None  # the user a client key is bound to

    def act_for(self, user: str) -> None:
        """A key bound to a user may only act for that user."""
        if not self.may_act_for(user):
            raise forbidden(f"this key acts for user {self.user!r}, not {user!r}")

    def may_act_for(self, user: str) -> bool:
        return self.role == "admin" or self.user is None or self.user == user


def caller(state: StateDep, db: SessionDep, authorization: Annotated[str | None, Header()] = None) -> Caller:
    """The caller's key, checked in a transaction of its own: FastAPI runs the handler in another hop to the
    thread pool, and a request waiting for a thread must not hold a pooled connection meanwhile (under load,
    requests queued with connections held emptied the pool, and the running ones timed out waiting for one)."""
    try:
        return authenticate(state, db, authorization)
    finally:
        db.rollback()  # nothing was written: this only hands the connection back


def authenticate(state: AppState, db: Session, authorization: str | None) -> Caller:
    """The key in ``authorization`` (a Bearer header), its role and user, and the per-key rate limit; a 401
    or 429 ``ApiError`` otherwise. Reads in ``db``'s transaction (the serving generation, on a miss the key)."""
    if not state.settings.require_auth:
        return Caller(None, "admin", None)
    if not authorization:
        raise unauthorized("send an API key: Authorization: Bearer KEY (create one with `procab keys create`)")
    scheme, _, key = authorization.partition(" ")
    if scheme.lower() != "bearer" or not key.strip():
        raise unauthorized("the Authorization header must be 'Bearer KEY'")
    started = time.perf_counter()
    digest = digest_of(key.strip())
    # Kept per serving generation: creating or revoking any key raises it, in every process at once.
    found = state.predictor.registry.serving.get(
        db, ("key", digest), lambda: queries.find_api_key(db, digest=digest), keep_none=False
    )
    state.metrics.stage("auth", time.perf_counter() - started)
    if found is None:
        raise unauthorized("unknown or revoked API key")
    row, user = found
    wait = state.limiter.take(row.id)
    if wait > 0.0:
        raise too_many(f"this key sent more than {state.settings.rate_limit_per_s:g} requests a second", wait)
    return Caller(row.id, row.role, user)


CallerDep = Annotated[Caller, Depends(caller)]


async def admin(who: CallerDep) -> Caller:
    if who.role != "admin":
        raise forbidden("this endpoint needs an admin key")
    return who


AdminDep = Annotated[Caller, Depends(admin)]


#: operations anyone may call, without a key
OPEN_PATHS = frozenset({"/healthz", "/readyz", "/metrics"})


def document_security(schema: dict[str, Any]) -> dict[str, Any]:
    """The OpenAPI document's bearer scheme (the /docs Authorize button): every operation but the open ones
    requires it, and the ``authorization`` header is no longer listed as a parameter of its own."""
    schemes = schema.setdefault("components", {}).setdefault("securitySchemes", {})
    schemes["apiKey"] = {
        "type": "http",
        "scheme": "bearer",
        "description": "an API key (`procab keys create`): sent as `Authorization: Bearer <key>`",
    }
    for path, operations in schema.get("paths", {}).items():
        for operation in operations.values():
            parameters = [p for p in operation.get("parameters", []) if p.get("name", "").lower() != "authorization"]
            if parameters:
                operation["parameters"] = parameters
            else:
                operation.pop("parameters", None)
            if path not in OPEN_PATHS and path.startswith("/v1/"):
                operation["security"] = [{"apiKey": []}]
    return schema
