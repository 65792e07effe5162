"""Admin (admin key): retraining, jobs, weights and rollback."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Response, status
from sqlalchemy import select

from app.api.deps import AdminDep, SessionDep, StateDep
from app.api.errors import invalid, not_found
from app.api.schemas import JobCreated, JobOut, JobsOut, NetworkName, RetrainIn, WeightsOut
from app.db import queries
from app.db.tables import Network, TrainingJob, User, Weights
from app.jobs.background import ensure_worker
from app.jobs.training import TrainingParameters
from models.maxent.attributes import missing_columns

#: a stored row's id, within the range both databases hold (PostgreSQL's integer is 32-bit)
RowId = Annotated[int, Path(ge=1, le=2**31 - 1)]

router = APIRouter(prefix="/v1/admin", tags=["admin"])


def _job_out(job: TrainingJob, network: str) -> JobOut:
    return JobOut(
        id=job.id,
        network=network,
        scope=job.scope,
        status=job.status,
        progress=round(job.progress, 3),
        stage=job.stage,
        error=job.error,
        result=job.result,
        created_at=job.created_at.timestamp(),
        started_at=job.started_at.timestamp() if job.started_at else None,
        finished_at=job.finished_at.timestamp() if job.finished_at else None,
    )


def _weights_out(row: Weights, network: str, active: bool) -> WeightsOut:
    return WeightsOut(
        id=row.id,
        network=network,
        scope=row.scope,
        key=row.scope_key,
        active=active,
        job_id=row.job_id,
        created_at=row.created_at.timestamp(),
        metrics=row.metrics,
        theta=dict(zip(row.feature_names, row.theta, strict=True)),
    )


@router.post("/retrain", status_code=status.HTTP_202_ACCEPTED, response_model=JobCreated)
def retrain(
    response: Response, state: StateDep, db: SessionDep, _: AdminDep, body: RetrainIn | None = None
) -> JobCreated:
    """Queue a training job (no body: retrain everything; 409 while another runs on the scope). A worker
    runs it; without one (the embedded default) this process starts one in the background. ``Location``
    names the job to poll."""
    body = body or RetrainIn()
    network = state.predictor.registry.network_row(db, body.network)
    if body.scope == "users":
        known = set(db.scalars(select(User.external_id).where(User.external_id.in_(body.users))))
        unknown = [user for user in body.users if user not in known]
        if unknown:
            shown = ", ".join(unknown[:5]) + (f" and {len(unknown) - 5} more" if len(unknown) > 5 else "")
            raise invalid("users", f"no trips are stored for {shown}")
    # A job whose worker died is requeued (or failed) for good — committed on its own, so a 409 below does
    # not undo it — and, without a separate worker, this process starts one to run it.
    if queries.reap_stale_jobs(db, older_than=queries.STALE_AFTER):
        db.commit()
        if state.settings.embedded_worker:
            ensure_worker(state.settings, state.database_url)
    if body.types and body.scope != "all":
        raise invalid("types", "latent driver types need a full training (scope all)")
    if (body.attributes or body.attribute_features) and body.scope != "all":
        raise invalid("attributes", "attribute features need a full training (scope all)")
    if len(set(body.attributes)) != len(body.attributes):
        raise invalid("attributes", "an attribute is named twice")
    if body.attributes:
        missing = missing_columns(list(queries.user_attributes(db).values()), body.attributes)
        if missing:
            raise invalid("attributes", f"no user has the attribute {', '.join(missing)} (see `procab users import`)")
    if body.attribute_features:
        unknown = sorted(set(body.attribute_features) - set(network.feature_names))
        if unknown:
            raise invalid("attribute_features", f"unknown features: {', '.join(unknown)}")
        if not body.attributes:
            raise invalid("attribute_features", "attribute_features need attributes")
    parameters = TrainingParameters(
        users=list(body.users),
        types=body.types,
        attributes=list(body.attributes),
        attribute_features=list(body.attribute_features),
    )
    job = queries.enqueue_job(db, network_id=network.id, scope=body.scope, parameters=parameters.to_json())
    db.commit()
    if state.settings.embedded_worker:
        ensure_worker(state.settings, state.database_url)
    response.headers["Location"] = f"/v1/admin/jobs/{job.id}"
    return JobCreated(job_id=job.id, status=job.status)


@router.get("/jobs", response_model=JobsOut)
def list_jobs(
    db: SessionDep,
    _: AdminDep,
    network: Annotated[NetworkName | None, Query()] = None,
    status: Annotated[Literal["queued", "running", "succeeded", "failed"] | None, Query()] = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> JobsOut:
    """Training jobs, newest first (as ``procab jobs list``), optionally of one network or status."""
    network_id = None if network is None else queries.get_network(db, name=network).id
    rows = queries.list_jobs(db, network_id=network_id, status=status, limit=limit + 1, offset=offset)
    return JobsOut(
        jobs=[_job_out(job, name) for job, name in rows[:limit]],
        next_offset=offset + limit if len(rows) > limit else None,
    )


@router.get("/jobs/{job_id}", response_model=JobOut)
def get_job(job_id: RowId, db: SessionDep, _: AdminDep) -> JobOut:
    job = queries.get_job(db, job_id=job_id)
    network = db.scalar(select(Network.name).where(Network.id == job.network_id)) or "?"
    return _job_out(job, network)


@router.get("/weights", response_model=list[WeightsOut])
def list_weights(db: SessionDep, _: AdminDep, network: str | None = None, limit: int = 100) -> list[WeightsOut]:
    """Stored weights, newest first, with which are active."""
    network_id = queries.get_network(db, name=network).id if network else None
    names = dict(db.execute(select(Network.id, Network.name)).all())
    return [
        _weights_out(row, names.get(row.network_id, "?"), active)
        for row, active in queries.list_weights(db, network_id=network_id, limit=min(max(limit, 1), 1000))
    ]


@router.post("/weights/{weights_id}/activate", response_model=WeightsOut)
def activate(weights_id: RowId, db: SessionDep, _: AdminDep) -> WeightsOut:
    """Serve this weights row for its scope again (rollback); picked up by every API process at once."""
    if db.get(Weights, weights_id) is None:
        raise not_found(f"weights {weights_id} do not exist")
    row = queries.activate_weights(db, weights_id=weights_id)
    db.commit()
    name = db.scalar(select(Network.name).where(Network.id == row.network_id)) or "?"
    return _weights_out(row, name, True)
