"""GET /healthz (the process answers), /readyz (database migrated, networks loadable), /metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from sqlalchemy import select, text

from app.api.deps import StateDep
from app.db.migrate import current_revision, head_revision
from app.db.tables import Network

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", responses={503: {"description": "not ready: the checks say why"}})
def readyz(state: StateDep) -> JSONResponse:
    checks: dict[str, str] = {}
    ready = True
    try:
        with state.factory() as db:
            db.execute(text("SELECT 1"))
            revision = current_revision(db.get_bind())  # type: ignore[arg-type]
            checks["database"] = "ok" if revision == head_revision() else f"at {revision}, needs {head_revision()}"
            ready &= revision == head_revision()
            rows = db.scalars(select(Network)).all()
        names = sorted({row.name for row in rows})
        checks["networks"] = ", ".join(names) if names else "none registered"
        ready &= bool(names)
        for row in rows:
            state.predictor.registry.network(row)  # loads (and caches) the artifact
    except Exception as exc:  # readiness reports every failure as not ready
        checks["error"] = f"{type(exc).__name__}: {exc}"
        ready = False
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
