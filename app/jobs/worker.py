"""Running queued training jobs: ``procab worker`` (a loop), ``procab train`` (one job, now)."""

from __future__ import annotations

import math
import os
import socket
import time
from collections.abc import Callable
from datetime import timedelta
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.db import queries
from app.db.engine import transaction
from app.db.queries import STALE_AFTER
from app.jobs.executors import Executor
from app.jobs.training import TrainingParameters, run_job


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def run_worker(
    factory: sessionmaker[Session],
    *,
    data_dir: Path,
    executor: Executor | None = None,
    once: bool = False,
    poll_s: float = 2.0,
    stale_after: timedelta = STALE_AFTER,
    heartbeat_s: float = 5.0,
    say: Callable[[str], None] = print,
    should_stop: Callable[[], bool] = lambda: False,
    retention: timedelta | None = None,
) -> int:
    """Claim and run queued jobs until stopped (``once``: until the queue is empty). Before each claim,
    running jobs with a stale heartbeat are requeued or failed, and (given ``retention``, at most hourly)
    raw points older than it are dropped. Returns the number of jobs run."""
    worker = worker_name()
    ran = 0
    purged_at = -math.inf
    while not should_stop():
        if retention is not None and time.monotonic() - purged_at >= 3600.0:
            with transaction(factory) as session:
                purged = queries.purge_raw_points(session, older_than=retention)
            purged_at = time.monotonic()
            if purged["trips"] or purged["live_points"]:
                say(f"retention: dropped the points of {purged['trips']} trips and {purged['live_points']} live points")
        with transaction(factory) as session:
            for job_id, action in queries.reap_stale_jobs(session, older_than=stale_after):
                say(f"job {job_id}: {action} (its worker stopped sending heartbeats)")
            claimed = queries.claim_job(session, worker=worker)
        if claimed is None:
            if once:
                break
            time.sleep(poll_s)
            continue
        job_id = claimed
        say(f"job {job_id}: claimed by {worker}")
        try:
            result = run_job(
                factory, data_dir=data_dir, job_id=job_id, worker=worker, executor=executor, heartbeat_s=heartbeat_s
            )
            say(f"job {job_id}: succeeded, {result['weights']} weights rows active")
        except Exception as exc:  # the job is marked failed with the reason; the worker carries on
            say(f"job {job_id}: failed: {type(exc).__name__}: {exc}")
        ran += 1
    return ran


def train_now(
    factory: sessionmaker[Session],
    *,
    data_dir: Path,
    network_id: int,
    scope: str = "all",
    parameters: TrainingParameters | None = None,
    executor: Executor | None = None,
    on_progress: Callable[[float, str], None] | None = None,
) -> tuple[int, dict[str, Any]]:
    """Queue a job and run it in this process (it still holds the scope lock and beats like any other)."""
    worker = worker_name()
    with transaction(factory) as session:
        queries.reap_stale_jobs(session, older_than=STALE_AFTER)
    with transaction(factory) as session:
        job = queries.enqueue_job(
            session, network_id=network_id, scope=scope, parameters=(parameters or TrainingParameters()).to_json()
        )
        job_id = job.id
    with transaction(factory) as session:
        claimed = queries.claim_job(session, worker=worker, job_id=job_id)
    if claimed is None:  # a worker was quicker; it runs the job
        return job_id, {"claimed_by_another_worker": True}
    result = run_job(
        factory, data_dir=data_dir, job_id=job_id, worker=worker, executor=executor, on_progress=on_progress
    )
    return job_id, result
