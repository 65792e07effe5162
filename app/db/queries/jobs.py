"""Training jobs: the queue, claims, progress, failures and the reaper."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db.base import utc_now
from app.db.queries.common import NotFoundError, ScopeBusyError
from app.db.tables import (
    Network,
    TrainingJob,
)


def enqueue_job(
    session: Session, *, network_id: int, scope: str = "all", parameters: dict[str, Any] | None = None
) -> TrainingJob:
    """Queue a training job; refused (``ScopeBusyError``) while another job on the scope is queued or
    running — the database's partial unique index decides, so two processes cannot both get in."""
    job = TrainingJob(network_id=network_id, scope=scope, status="queued", parameters=parameters or {})
    try:
        with session.begin_nested():
            session.add(job)
            session.flush()
    except IntegrityError:
        busy = session.scalar(
            select(TrainingJob.id).where(
                TrainingJob.network_id == network_id,
                TrainingJob.scope == scope,
                TrainingJob.status.in_(("queued", "running")),
            )
        )
        raise ScopeBusyError(
            f"job {busy} on scope {scope!r} is still queued or running (queued jobs run when `procab worker` does)"
        ) from None
    return job


def get_job(session: Session, *, job_id: int) -> TrainingJob:
    job = session.get(TrainingJob, job_id)
    if job is None:
        raise NotFoundError(f"job {job_id} does not exist")
    return job


def list_jobs(
    session: Session, *, network_id: int | None = None, status: str | None = None, limit: int, offset: int = 0
) -> list[tuple[TrainingJob, str]]:
    """Training jobs newest first, each with its network's name."""
    query = select(TrainingJob, Network.name).join(Network, Network.id == TrainingJob.network_id)
    if network_id is not None:
        query = query.where(TrainingJob.network_id == network_id)
    if status is not None:
        query = query.where(TrainingJob.status == status)
    rows = session.execute(query.order_by(TrainingJob.id.desc()).limit(limit).offset(offset)).all()
    return [(job, name) for job, name in rows]


def claim_job(session: Session, *, worker: str, job_id: int | None = None) -> int | None:
    """Mark the oldest queued job (or ``job_id``) running for ``worker``; None if there is none or another
    worker got it first. The conditional UPDATE is atomic on both backends, so a job is claimed once."""
    candidates = select(TrainingJob.id).where(TrainingJob.status == "queued").order_by(TrainingJob.id)
    if job_id is not None:
        candidates = candidates.where(TrainingJob.id == job_id)
    now = utc_now()
    for candidate in session.scalars(candidates.limit(5)).all():
        claimed = session.execute(
            update(TrainingJob)
            .where(TrainingJob.id == candidate, TrainingJob.status == "queued")
            .values(
                status="running",
                worker=worker,
                started_at=now,
                heartbeat_at=now,
                attempts=TrainingJob.attempts + 1,
                stage="starting",
            )
        )
        if claimed.rowcount == 1:  # type: ignore[attr-defined]
            return candidate
    return None


def report_progress(session: Session, *, job_id: int, worker: str, progress: float, stage: str) -> bool:
    """Store progress (and a heartbeat); False when the job is no longer this worker's to run."""
    result = session.execute(
        update(TrainingJob)
        .where(TrainingJob.id == job_id, TrainingJob.status == "running", TrainingJob.worker == worker)
        .values(progress=min(max(progress, 0.0), 1.0), stage=stage[:200], heartbeat_at=utc_now())
    )
    return result.rowcount == 1  # type: ignore[attr-defined]


def fail_job(session: Session, *, job_id: int, error: str) -> None:
    session.execute(
        update(TrainingJob)
        .where(TrainingJob.id == job_id)
        .values(status="failed", error=error[:10_000], finished_at=utc_now())
    )


def reap_stale_jobs(session: Session, *, older_than: timedelta, max_attempts: int = 2) -> list[tuple[int, str]]:
    """Running jobs whose heartbeat is older than ``older_than`` (their worker died): requeued while they
    have attempts left, else failed. Returns (job id, what was done)."""
    cutoff = utc_now() - older_than
    stale = session.scalars(
        select(TrainingJob).where(TrainingJob.status == "running", TrainingJob.heartbeat_at < cutoff)
    ).all()
    done = []
    for job in stale:
        if job.attempts < max_attempts:
            job.status, job.worker, job.stage = "queued", None, f"requeued: worker {job.worker} stopped beating"
            job.progress = 0.0  # the next attempt starts over
            done.append((job.id, "requeued"))
        else:
            job.status, job.finished_at = "failed", utc_now()
            job.error = f"worker {job.worker} stopped (no heartbeat since {job.heartbeat_at:%Y-%m-%d %H:%M:%S} UTC)"
            done.append((job.id, "failed"))
    session.flush()
    return done
