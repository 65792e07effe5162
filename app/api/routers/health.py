"""GET /healthz (the process answers), /readyz (database migrated, networks loaded and warm), /metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from sqlalchemy import select, text

from app.api.deps import StateDep
from app.db.migrate import current_revision, head_revision
from app.db.tables import Network

router = APIRouter(tags=["health"])


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """The process answers (on the event loop: whatever the request threads and the warm-up are doing)."""
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"description": "not ready: the checks say why"}})
def readyz(state: StateDep) -> JSONResponse:
    """Ready when the database is reachable and migrated and the start-up's warm-up is over with every
    network servable; reports what is loaded and what is still loading. Loads nothing itself."""
    checks: dict[str, Any] = {}
    ready = True
    try:
        with state.factory() as db:
            db.execute(text("SELECT 1"))
            revision = current_revision(db.get_bind())  # type: ignore[arg-type]
            checks["database"] = "ok" if revision == head_revision() else f"at {revision}, needs {head_revision()}"
            ready &= revision == head_revision()
            names = sorted(set(db.scalars(select(Network.name))))
    except Exception as exc:  # readiness reports every failure as not ready
        checks["database"] = f"{type(exc).__name__}: {exc}"
        return JSONResponse({"status": "not ready", "checks": checks}, status_code=503)
    warm = state.warmup.status
    pool = state.predictor.registry.networks.status()
    checks["networks"] = f"{len(names)} registered" if names else "none registered"
    ready &= bool(names)
    checks["warm_up"] = (
        f"done in {warm.seconds:.1f} s"
        if warm.finished
        else f"{warm.done} of {warm.total} networks" + (f", now {warm.current}" if warm.current else "")
    )
    ready &= warm.finished and not warm.failed
    checks["loaded"] = list(pool.loaded)
    if pool.loading:
        checks["loading"] = list(pool.loading)
    if warm.skipped:
        checks["skipped"] = warm.skipped  # over the memory cap: each loads at its first request
    if warm.failed:
        checks["failed"] = warm.failed
    checks["memory_mb"] = {"networks": round(pool.nbytes / 2**20, 1), "cap": round(pool.max_bytes / 2**20, 1)}
    return JSONResponse(
        {"status": "ready" if ready else "not ready", "checks": checks}, status_code=200 if ready else 503
    )


@router.get(
    "/metrics",
    response_class=Response,
    responses={
        200: {
            "content": {"text/plain; version=0.0.4": {"schema": {"type": "string"}}},
            "description": "Prometheus text exposition",
        }
    },
)
def metrics(state: StateDep) -> Response:
    """Prometheus metrics of this process (text exposition format)."""
    return state.metrics.exposition()
