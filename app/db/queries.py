"""Query functions over the tables (keyword-only arguments; the caller owns the transaction)."""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import and_, bindparam, delete, func, or_, select, true, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.db import generation
from app.db.base import utc_now
from app.db.tables import (
    ActiveWeights,
    ApiKey,
    Incident,
    LivePoint,
    LiveTrip,
    Network,
    ServingGeneration,
    TrainingJob,
    TravelTimesRow,
    Trip,
    User,
    Weights,
)
from models.errors import ProcabError
from models.maxent.attributes import NO_LEVELS, AttributeEncoding
from models.maxent.destinations import PriorChoice

#: a running job whose heartbeat is older than this has lost its worker
STALE_AFTER = timedelta(seconds=60)


class NotFoundError(ProcabError):
    """A row the caller named does not exist."""


class ScopeBusyError(ProcabError):
    """Another training job on the same network and scope is queued or running."""


# -- networks ---------------------------------------------------------------------------------------------
def register_network(
    session: Session,
    *,
    name: str,
    version: str,
    artifact: str,
    feature_names: Sequence[str],
    feature_set_version: int,
    n_segments: int,
    n_turns: int,
) -> Network:
    """The row for (name, version), created if new."""
    row = session.scalar(select(Network).where(Network.name == name, Network.version == version))
    if row is None:
        row = Network(
            name=name,
            version=version,
            artifact=artifact,
            feature_names=list(feature_names),
            feature_set_version=feature_set_version,
            n_segments=n_segments,
            n_turns=n_turns,
        )
        session.add(row)
        session.flush()
    return row


def get_network(session: Session, *, name: str, version: str | None = None) -> Network:
    """The row for (name, version); without a version, the newest registered one."""
    query = select(Network).where(Network.name == name)
    if version is not None:
        query = query.where(Network.version == version)
    row = session.scalar(query.order_by(Network.id.desc()).limit(1))
    if row is None:
        raise NotFoundError(f"network {name!r}" + (f" version {version}" if version else "") + " is not registered")
    return row


# -- users --------------------------------------------------------------------------------------------------
def ensure_user(session: Session, *, external_id: str) -> User:
    """The user with this external id, created (in the default group) if new."""
    row = session.scalar(select(User).where(User.external_id == external_id))
    if row is None:
        row = User(external_id=external_id, group_key="default", attributes={})
        session.add(row)
        session.flush()
    return row


def upsert_users(session: Session, *, rows: Iterable[tuple[str, str, dict[str, Any]]]) -> tuple[int, int]:
    """(external id, group key, attributes) per user: created or updated. Returns (created, updated)."""
    created = updated = 0
    for external_id, group_key, attributes in rows:
        row = session.scalar(select(User).where(User.external_id == external_id))
        if row is None:
            session.add(User(external_id=external_id, group_key=group_key, attributes=attributes))
            created += 1
        else:
            row.group_key = group_key
            row.attributes = attributes
            updated += 1
    session.flush()
    return created, updated


def user_groups(session: Session, *, users: Sequence[str]) -> list[tuple[str, str]]:
    """(external id, group key) of the named users that exist."""
    if not users:
        return []
    query = select(User.external_id, User.group_key).where(User.external_id.in_(list(users)))
    return [(external_id, group) for external_id, group in session.execute(query)]


def user_attributes(session: Session) -> dict[str, dict[str, Any]]:
    """External id → attributes of every user that has any (``users import``), trips or not."""
    query = select(User.external_id, User.attributes)
    return {external_id: dict(attributes) for external_id, attributes in session.execute(query) if attributes}


# -- trips ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NewTrip:
    """A matched trip to store: raw points [[lon, lat, t|None]], the matched segment path and its quality."""

    user: str
    external_id: str
    source: str
    points: list[list[float | None]]
    segment_path: list[int]
    matched_share: float
    breaks: int
    #: "trip" or "piece" (``app.io.traces.KIND_TAG``): a piece's ends are not an origin and a destination
    kind: str = "trip"


def add_trips(session: Session, *, network: Network, trips: Iterable[NewTrip]) -> tuple[int, int]:
    """Store trips; a trip already stored (same network, user and external id) is left as it is, so an
    import can be rerun. Returns (added, already present)."""
    added = present = 0
    users: dict[str, User] = {}
    for trip in trips:
        user = users.get(trip.user) or ensure_user(session, external_id=trip.user)
        users[trip.user] = user
        exists = session.scalar(
            select(Trip.id).where(
                Trip.network_id == network.id, Trip.user_id == user.id, Trip.external_id == trip.external_id
            )
        )
        if exists is not None:
            present += 1
            continue
        first_time = trip.points[0][2] if trip.points else None
        started = (
            datetime.fromtimestamp(first_time, UTC) if first_time is not None and math.isfinite(first_time) else None
        )
        session.add(
            Trip(
                network_id=network.id,
                user_id=user.id,
                external_id=trip.external_id,
                source=trip.source,
                started_at=started,
                points=trip.points,
                segment_path=trip.segment_path,
                matched_share=trip.matched_share,
                breaks=trip.breaks,
                kind=trip.kind,
            )
        )
        added += 1
    session.flush()
    return added, present


def list_users(session: Session, *, only: str | None = None, limit: int, offset: int = 0) -> list[tuple[str, str, int]]:
    """(user id, group, stored trips) by user id, optionally just one user."""
    trips = select(func.count(Trip.id)).where(Trip.user_id == User.id).correlate(User).scalar_subquery()
    query = select(User.external_id, User.group_key, trips).order_by(User.external_id)
    if only is not None:
        query = query.where(User.external_id == only)
    return [(u, g, int(n)) for u, g, n in session.execute(query.limit(limit).offset(offset)).all()]


def list_user_trips(
    session: Session, *, user: str, network_id: int | None = None, limit: int, offset: int = 0
) -> list[tuple[Trip, str]]:
    """A user's stored trips, newest first (by start, then id), each with its network's name."""
    query = (
        select(Trip, Network.name)
        .join(User, User.id == Trip.user_id)
        .join(Network, Network.id == Trip.network_id)
        .where(User.external_id == user)
    )
    if network_id is not None:
        query = query.where(Trip.network_id == network_id)
    query = query.order_by(Trip.started_at.desc(), Trip.id.desc()).limit(limit).offset(offset)
    return [(trip, name) for trip, name in session.execute(query).all()]


def get_user_trip(session: Session, *, user: str, trip_id: int) -> tuple[Trip, str]:
    """One stored trip of a user, with its network's name (NotFound for another user's trip too)."""
    found = session.execute(
        select(Trip, Network.name)
        .join(User, User.id == Trip.user_id)
        .join(Network, Network.id == Trip.network_id)
        .where(User.external_id == user, Trip.id == trip_id)
    ).first()
    if found is None:
        raise NotFoundError(f"user {user!r} has no stored trip {trip_id}")
    return found[0], found[1]


def trip_id_of(session: Session, *, network_id: int, user: str, external_id: str) -> int | None:
    query = (
        select(Trip.id)
        .join(User, User.id == Trip.user_id)
        .where(Trip.network_id == network_id, User.external_id == user, Trip.external_id == external_id)
    )
    return session.scalar(query)


@dataclass(frozen=True)
class TrainingTrip:
    trip_id: int
    user: str
    group: str
    started_at: datetime | None
    segment_path: list[int]
    kind: str = "trip"  # "piece": its ends are not an origin and a destination


def training_trips(session: Session, *, network_id: int, users: Sequence[str] | None = None) -> list[TrainingTrip]:
    """Every stored trip on the network with at least two matched segments, oldest first (untimed last)."""
    query = (
        select(Trip.id, User.external_id, User.group_key, Trip.started_at, Trip.segment_path, Trip.kind)
        .join(User, User.id == Trip.user_id)
        .where(Trip.network_id == network_id)
        .order_by(Trip.started_at.is_(None), Trip.started_at, Trip.id)  # untimed trips last, on both backends
    )
    if users is not None:
        query = query.where(User.external_id.in_(list(users)))
    return [
        TrainingTrip(trip_id, user, group, started, list(path), kind)
        for trip_id, user, group, started, path, kind in session.execute(query)
        if len(path) >= 2
    ]


# -- training jobs --------------------------------------------------------------------------------------------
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


# -- weights ----------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NewWeights:
    scope: str
    scope_key: str
    theta: list[float]
    metrics: dict[str, Any]
    #: (m,) per-segment residuals this row carries (the population row of a run with residuals)
    segment_rewards: NDArray[np.float64] | None = None
    #: the stored row whose residuals θ was fitted on top of (in a run whose own row carries residuals, every
    #: other row of the run was fitted on top of that one: ``store_and_activate`` points them at it)
    residuals_from: int | None = None


def store_and_activate(
    session: Session,
    *,
    network: Network,
    job_id: int | None,
    feature_names: Sequence[str],
    feature_set_version: int,
    weights: Sequence[NewWeights],
) -> list[Weights]:
    """Insert a training run's weights rows and make them the active ones, in the caller's transaction (so
    either all of them serve or none do)."""
    rows = [
        Weights(
            network_id=network.id,
            scope=w.scope,
            scope_key=w.scope_key,
            feature_set_version=feature_set_version,
            feature_names=list(feature_names),
            theta=[float(x) for x in w.theta],
            metrics=w.metrics,
            job_id=job_id,
            segment_rewards=None if w.segment_rewards is None else np.asarray(w.segment_rewards, "<f8").tobytes(),
            residuals_from=w.residuals_from,
        )
        for w in weights
    ]
    # A full run (it has a population row) replaces the last full run's types and attribute combinations,
    # whatever their number: none of them may outlive the population their weights were fitted beside.
    if any(w.scope == "population" for w in weights):
        session.execute(
            delete(ActiveWeights).where(
                ActiveWeights.network_id == network.id, ActiveWeights.scope.in_(("type", "attribute"))
            )
        )
    session.add_all(rows)
    session.flush()
    carrier = next((row.id for row, w in zip(rows, weights, strict=True) if w.segment_rewards is not None), None)
    if carrier is not None:
        for row, w in zip(rows, weights, strict=True):
            if w.segment_rewards is None:
                row.residuals_from = carrier
    for row in rows:
        _point_at(session, row)
    session.flush()
    return rows


def segment_rewards_of(session: Session, row: Weights) -> NDArray[np.float64] | None:
    """(m,) the per-segment residuals a weights row's θ goes with: its own, or those of the row it names;
    None for a row fitted without residuals."""
    carrier = row if row.segment_rewards is not None else None
    if carrier is None and row.residuals_from is not None:
        carrier = session.get(Weights, row.residuals_from)
    if carrier is None or carrier.segment_rewards is None:
        return None
    return np.frombuffer(carrier.segment_rewards, dtype="<f8").astype(np.float64)


def _point_at(session: Session, row: Weights) -> None:
    pointer = session.get(ActiveWeights, (row.network_id, row.scope, row.scope_key))
    if pointer is None:
        session.add(
            ActiveWeights(network_id=row.network_id, scope=row.scope, scope_key=row.scope_key, weights_id=row.id)
        )
    else:
        pointer.weights_id = row.id
        pointer.activated_at = utc_now()


def activate_weights(session: Session, *, weights_id: int) -> Weights:
    """Make one stored weights row the active one for its scope (a rollback to an earlier training)."""
    row = session.get(Weights, weights_id)
    if row is None:
        raise NotFoundError(f"weights {weights_id} do not exist")
    _point_at(session, row)
    session.flush()
    return row


def active_weights(session: Session, *, network_id: int) -> dict[tuple[str, str], Weights]:
    """(scope, key) → the active row, for one network."""
    query = (
        select(ActiveWeights.scope, ActiveWeights.scope_key, Weights)
        .join(Weights, Weights.id == ActiveWeights.weights_id)
        .where(ActiveWeights.network_id == network_id)
    )
    return {(scope, key): row for scope, key, row in session.execute(query)}


def list_weights(session: Session, *, network_id: int | None = None, limit: int = 100) -> list[tuple[Weights, bool]]:
    """Newest weights rows first, each with whether it is active."""
    query = select(Weights).order_by(Weights.id.desc()).limit(limit)
    if network_id is not None:
        query = query.where(Weights.network_id == network_id)
    active_ids = set(session.scalars(select(ActiveWeights.weights_id)))
    return [(row, row.id in active_ids) for row in session.scalars(query)]


def count_active_weights(session: Session, *, network_id: int) -> int:
    """How many weights rows serve some scope of a network (what a serving cache could ever hold of it)."""
    return int(
        session.scalar(select(func.count()).select_from(ActiveWeights).where(ActiveWeights.network_id == network_id))
        or 0
    )


#: attribute encodings of weights rows by id (rows never change: a training inserts new ones)
_ENCODINGS: dict[int, AttributeEncoding] = {}
_ENCODINGS_KEPT = 64
_ENCODINGS_LOCK = threading.Lock()


def _attribute_key(session: Session, weights_id: int, user: str) -> str | None:
    """The level combination a user's stored attributes fall in, under the encoding of the attribute row
    ``weights_id`` (every attribute row of a run shares it); None without attributes it knows."""
    attributes = session.scalar(select(User.attributes).where(User.external_id == user))
    if not attributes:
        return None
    with _ENCODINGS_LOCK:
        encoding = _ENCODINGS.get(weights_id)
    if encoding is None:
        row = session.get(Weights, weights_id)
        if row is None or "encoding" not in (row.metrics or {}):
            return None
        encoding = AttributeEncoding.from_json(row.metrics["encoding"])
        with _ENCODINGS_LOCK:
            while len(_ENCODINGS) >= _ENCODINGS_KEPT:
                _ENCODINGS.pop(next(iter(_ENCODINGS)))
            _ENCODINGS[weights_id] = encoding
    key = encoding.key(attributes)
    return None if key == NO_LEVELS else key


_USER_GROUP = select(
    func.coalesce(select(User.group_key).where(User.external_id == bindparam("user")).scalar_subquery(), "default")
).scalar_subquery()
_WEIGHTS_FOR_USER = select(ActiveWeights.scope, ActiveWeights.scope_key, ActiveWeights.weights_id).where(
    ActiveWeights.network_id == bindparam("network_id"),
    or_(
        ActiveWeights.scope == "population",
        ActiveWeights.scope == "attribute",
        and_(ActiveWeights.scope == "user", ActiveWeights.scope_key == bindparam("user")),
        and_(ActiveWeights.scope == "group", ActiveWeights.scope_key == _USER_GROUP),
    ),
)
_WEIGHTS_FOR_NOBODY = select(ActiveWeights.scope, ActiveWeights.scope_key, ActiveWeights.weights_id).where(
    ActiveWeights.network_id == bindparam("network_id"),
    or_(
        ActiveWeights.scope == "population",
        and_(ActiveWeights.scope == "group", ActiveWeights.scope_key == "default"),
    ),
)


def active_weights_id_for_user(session: Session, *, network_id: int, user: str | None) -> tuple[int, str, str]:
    """(weights id, scope, key) of the active weights that serve a user: theirs, else those of the combination
    of attributes they have (``models.maxent.attributes``, when a training learned attributes), else their group's,
    else the population's — one indexed query (and one more for a user without their own row on a network
    with attribute rows), so serving can check it on every request. A user unknown to the database is served
    from the default group, then the population."""
    if user is None:
        rows = session.execute(_WEIGHTS_FOR_NOBODY, {"network_id": network_id}).all()
    else:
        rows = session.execute(_WEIGHTS_FOR_USER, {"network_id": network_id, "user": user}).all()
    found = {scope: (weights_id, scope, key) for scope, key, weights_id in rows if scope != "attribute"}
    combinations = {key: weights_id for scope, key, weights_id in rows if scope == "attribute"}
    if "user" not in found and combinations and user is not None:
        key = _attribute_key(session, next(iter(combinations.values())), user)
        if key is not None and key in combinations:
            return combinations[key], "attribute", key
    for scope in ("user", "group", "population"):
        if scope in found:
            return found[scope]
    raise NotFoundError("no trained weights for this network yet (run `procab train`)")


#: the metrics of a population row that carry the destination prior's ``PriorChoice``: the kernel bandwidth (m)
#: and how much a driver's own past trip ends count (a number of trips; null for ∞, everyone's ends alone)
BANDWIDTH_METRIC = "destination_bandwidth_m"
USER_TRUST_METRIC = "destination_user_trust_trips"
PRIOR_HELD_OUT_METRIC = "destination_prior_held_out"


def prior_choice_metrics(choice: PriorChoice) -> dict[str, Any]:
    """The population row's metrics that store ``choice`` (JSON: ∞ as null)."""
    trust = choice.user_trust_trips
    return {
        BANDWIDTH_METRIC: choice.bandwidth_m,
        USER_TRUST_METRIC: trust if math.isfinite(trust) else None,
        PRIOR_HELD_OUT_METRIC: dict(choice.held_out),
    }


def destination_prior_choice(session: Session, *, network_id: int) -> PriorChoice:
    """The destination prior's ``PriorChoice`` the active population row's training made; the defaults where the
    row has none (trained before the choice was made) or no row is active."""
    metrics = session.scalar(
        select(Weights.metrics)
        .join(ActiveWeights, ActiveWeights.weights_id == Weights.id)
        .where(ActiveWeights.network_id == network_id, ActiveWeights.scope == "population")
    )
    metrics = metrics or {}
    default = PriorChoice()
    trust = metrics.get(USER_TRUST_METRIC, default.user_trust_trips)
    return PriorChoice(
        float(metrics.get(BANDWIDTH_METRIC, default.bandwidth_m)), math.inf if trust is None else float(trust)
    )


def weights_for_user(session: Session, *, network_id: int, user: str | None) -> tuple[Weights, str]:
    """The active weights row that serves a user, and the scope it comes from (see
    ``active_weights_id_for_user``)."""
    weights_id, scope, _ = active_weights_id_for_user(session, network_id=network_id, user=user)
    row = session.get(Weights, weights_id)
    assert row is not None
    return row, scope


_TRIPS: Any = Trip.__table__
_USER_ID = select(User.__table__.c.id).where(User.__table__.c.external_id == bindparam("user")).scalar_subquery()
_TRIP_END_KEYS = select(
    _USER_ID,
    select(func.max(_TRIPS.c.id))
    .where(_TRIPS.c.network_id == bindparam("network_id"), _TRIPS.c.user_id == _USER_ID)
    .scalar_subquery(),
    select(func.max(_TRIPS.c.id)).where(_TRIPS.c.network_id == bindparam("network_id")).scalar_subquery(),
    select(Network.__table__.c.trips_removed)
    .where(Network.__table__.c.id == bindparam("network_id"))
    .scalar_subquery(),
)


@dataclass(frozen=True)
class TripEndKeys:
    """What the cached trip ends of a network (everyone's and one user's) are valid for."""

    user_id: int | None  # None: the user is not known
    newest_of_user: int  # the user's newest stored trip id (0: none)
    newest: int  # everyone's
    removed: int  # the network's trip removals (a deletion raises it)


def trip_end_keys(session: Session, *, network_id: int, user: str | None) -> TripEndKeys:
    """The newest stored trip ids (the user's and everyone's), the user's id and the network's removals: one
    query, asked when a live trip's prior is built."""
    found = session.execute(_TRIP_END_KEYS, {"network_id": network_id, "user": user or ""}).one()
    user_id = None if user is None or found[0] is None else int(found[0])
    return TripEndKeys(
        user_id, int(found[1] or 0) if user_id is not None else 0, int(found[2] or 0), int(found[3] or 0)
    )


# -- API keys ----------------------------------------------------------------------------------------------------
def create_api_key(session: Session, *, digest: str, prefix: str, role: str, user: str | None, name: str) -> ApiKey:
    """Store a key's digest; a key bound to a user may act only for that user."""
    user_id = ensure_user(session, external_id=user).id if user is not None else None
    row = ApiKey(digest=digest, prefix=prefix, role=role, user_id=user_id, name=name)
    session.add(row)
    session.flush()
    return row


@dataclass(frozen=True)
class FoundKey:
    id: int
    role: str


#: The statements of every request's path, built once: a statement object keeps its compiled form and cache
#: key, so a request spends its time in the database, not in building SQL (``benchmarks.api``).
_FIND_KEY = (
    select(ApiKey.id, ApiKey.role, User.external_id)
    .outerjoin(User, User.id == ApiKey.user_id)
    .where(ApiKey.digest == bindparam("digest"), ApiKey.revoked_at.is_(None))
)


def find_api_key(session: Session, *, digest: str) -> tuple[FoundKey, str | None] | None:
    """The live key with this digest (its id and role) and the external id of the user it is bound to."""
    found = session.execute(_FIND_KEY, {"digest": digest}).first()
    return None if found is None else (FoundKey(found[0], found[1]), found[2])


def revoke_api_key(session: Session, *, key_id: int) -> None:
    row = session.get(ApiKey, key_id)
    if row is None:
        raise NotFoundError(f"key {key_id} does not exist")
    row.revoked_at = utc_now()


# -- live trips --------------------------------------------------------------------------------------------------
def create_live_trip(session: Session, *, trip_id: str, network_id: int, user: str) -> LiveTrip:
    row = LiveTrip(id=trip_id, network_id=network_id, user_id=ensure_user(session, external_id=user).id)
    session.add(row)
    session.flush()
    return row


_LIVE_TRIPS: Any = LiveTrip.__table__
_SERVING_GENERATION: Any = ServingGeneration.__table__
_COUNT_LIVE_POINTS = select(func.count()).select_from(LivePoint).where(LivePoint.trip_id == bindparam("trip_id"))
#: on the tables (Core): a live point's request reads columns, and loading ORM objects cost it more than the query
_LIVE_TRIP = (
    select(
        _LIVE_TRIPS.c.status,
        _LIVE_TRIPS.c.trip_id,
        _LIVE_TRIPS.c.network_id,
        User.__table__.c.external_id,
        _COUNT_LIVE_POINTS.scalar_subquery().label("points"),
    )
    .join(User.__table__, User.__table__.c.id == _LIVE_TRIPS.c.user_id)
    .where(_LIVE_TRIPS.c.id == bindparam("trip_id"))
)


@dataclass(frozen=True)
class FoundTrip:
    id: str
    status: str
    stored_trip_id: int | None  # the stored trip it became when it ended with ``keep``
    network_id: int
    user: str  # the user's external id
    points: int  # how many points it has stored


def get_live_trip(session: Session, *, trip_id: str) -> FoundTrip:
    """A live trip: its status, stored trip, network, its user's external id and its number of stored points
    (one query; none when ``prefetch_live_trip`` read it in this transaction)."""
    prefetched = session.info.pop(_PREFETCHED, None)
    if prefetched is not None and prefetched[0] == trip_id:
        found = prefetched[1]
    else:
        found = session.execute(_LIVE_TRIP, {"trip_id": trip_id}).first()
    if found is None:
        raise NotFoundError(f"trip {trip_id} does not exist")
    return FoundTrip(trip_id, str(found[0]), found[1], int(found[2]), str(found[3]), int(found[4]))


_PREFETCHED = generation.transaction_scoped("procab.live_trip")
_TRIP_ROW = _LIVE_TRIP.subquery()
#: the serving counter and a live trip's row (NULLs when there is no such trip) in one statement
_GENERATION_AND_LIVE_TRIP = (
    select(_SERVING_GENERATION.c.value, *_TRIP_ROW.c)
    .select_from(_SERVING_GENERATION.outerjoin(_TRIP_ROW, true()))
    .where(_SERVING_GENERATION.c.id == 1)
)


def prefetch_live_trip(session: Session, *, trip_id: str) -> None:
    """Read the serving counter and the live trip ``trip_id`` in one statement at the start of a transaction:
    ``generation.current`` and the next ``get_live_trip(trip_id)`` in it then read nothing (a live-point
    update's first two reads; what it read of the trip is only answered after the caller's key is checked)."""
    row = session.execute(_GENERATION_AND_LIVE_TRIP, {"trip_id": trip_id}).one()
    generation.remember(session, int(row[0]))
    session.info[_PREFETCHED] = (trip_id, None if row[1] is None else tuple(row[1:]))


_LIVE_POINTS = (
    select(LivePoint.seq, LivePoint.lon, LivePoint.lat, LivePoint.t)
    .where(LivePoint.trip_id == bindparam("trip_id"))
    .order_by(LivePoint.seq)
)


def live_points(session: Session, *, trip_id: str) -> list[tuple[int, float, float, float]]:
    """(seq, lon, lat, t) of a live trip, by seq."""
    return [tuple(row) for row in session.execute(_LIVE_POINTS, {"trip_id": trip_id})]  # type: ignore[misc]


class PointConflictError(ProcabError):
    """A point repeats a stored seq with other coordinates or time: a retry must send the same point."""


def _insert(dialect: str, target: Any) -> Any:
    """An INSERT of the backend's dialect (both have ON CONFLICT DO NOTHING)."""
    from sqlalchemy.dialects import postgresql, sqlite

    return (postgresql.insert if dialect == "postgresql" else sqlite.insert)(target)


_INSERT_POINT: dict[str, Any] = {}


def _insert_point(dialect: str) -> Any:
    """INSERT of one live point that skips a stored (trip, seq), built once per dialect — on the table (Core):
    with parameters, an ORM insert would be a bulk one, without a row count."""
    if dialect not in _INSERT_POINT:
        table: Any = LivePoint.__table__
        _INSERT_POINT[dialect] = _insert(dialect, table).on_conflict_do_nothing(index_elements=["trip_id", "seq"])
    return _INSERT_POINT[dialect]


def add_live_points(
    session: Session, *, trip_id: str, points: Sequence[tuple[int, float, float, float]]
) -> tuple[int, int]:
    """Store points whose seq is new; a seq already stored with the same (lon, lat, t) is a client's retry,
    ignored. Safe under concurrent identical retries (an insert that skips existing keys, on both backends).
    Raises ``PointConflictError`` — the caller rolls back, so nothing is half-stored — when a seq is stored
    (or repeated within the request) with other values. Returns (added, ignored)."""
    unique: dict[int, tuple[int, float, float, float]] = {}
    for point in points:
        earlier = unique.setdefault(point[0], point)
        if earlier != point:
            raise PointConflictError(f"seq {point[0]} is sent twice with different coordinates or times")
    rows = [{"trip_id": trip_id, "seq": seq, "lon": lon, "lat": lat, "t": t} for seq, lon, lat, t in unique.values()]
    dialect = session.get_bind().dialect.name
    now = utc_now()
    if len(rows) == 1:  # a live car's usual request: one statement, compiled once per dialect
        result = session.execute(_insert_point(dialect), {**rows[0], "received_at": now})
    else:
        statement = _insert(dialect, LivePoint).values([{**row, "received_at": now} for row in rows])
        result = session.execute(statement.on_conflict_do_nothing(index_elements=["trip_id", "seq"]))
    added = max(int(result.rowcount or 0), 0)  # type: ignore[attr-defined]
    if added < len(rows):  # some were stored already: only the very same point is a retry
        stored = session.execute(
            select(LivePoint.seq, LivePoint.lon, LivePoint.lat, LivePoint.t).where(
                LivePoint.trip_id == trip_id, LivePoint.seq.in_(list(unique))
            )
        )
        for seq, lon, lat, t in stored:
            if (seq, lon, lat, t) != unique[seq]:
                raise PointConflictError(
                    f"seq {seq} is stored already with other values ([{lon}, {lat}] at t={t:g}); "
                    "a retry must repeat the point exactly"
                )
    return added, len(points) - added


# -- privacy ---------------------------------------------------------------------------------------------------
def delete_user(session: Session, *, user: str) -> dict[str, Any]:
    """Remove a user and everything stored about them: trips, live trips and their points, user-scope
    weights rows (and which of them is active), API keys bound to them. In the caller's transaction.
    Returns what was removed, with the ids of the weights rows and live trips (for cache eviction); raises
    ``NotFoundError`` for an unknown user."""
    row = session.scalar(select(User).where(User.external_id == user))
    if row is None:
        raise NotFoundError(f"user {user} does not exist")
    live = list(session.scalars(select(LiveTrip.id).where(LiveTrip.user_id == row.id)))
    weights = list(session.scalars(select(Weights.id).where(Weights.scope == "user", Weights.scope_key == user)))
    counts = {
        "trips": session.scalar(select(func.count()).select_from(Trip).where(Trip.user_id == row.id)) or 0,
        "live_trips": len(live),
        "live_points": session.scalar(select(func.count()).select_from(LivePoint).where(LivePoint.trip_id.in_(live)))
        or 0,
        "weights": len(weights),
        "api_keys": session.scalar(select(func.count()).select_from(ApiKey).where(ApiKey.user_id == row.id)) or 0,
    }
    # Every API process keys its trip-end priors by (newest trip id, removals): a deletion must move the key.
    networks = select(Trip.network_id).where(Trip.user_id == row.id).distinct()
    session.execute(update(Network).where(Network.id.in_(networks)).values(trips_removed=Network.trips_removed + 1))
    # Explicit, children first (not left to ON DELETE CASCADE, which SQLite applies only with its pragma on).
    session.execute(delete(LivePoint).where(LivePoint.trip_id.in_(live)))
    session.execute(delete(LiveTrip).where(LiveTrip.user_id == row.id))
    session.execute(delete(ActiveWeights).where(ActiveWeights.weights_id.in_(weights)))
    session.execute(delete(Weights).where(Weights.id.in_(weights)))  # a user's row carries no residuals
    session.execute(delete(Trip).where(Trip.user_id == row.id))
    session.execute(delete(ApiKey).where(ApiKey.user_id == row.id))
    session.execute(delete(User).where(User.id == row.id))
    session.flush()
    return {"user": user, "deleted": counts, "weights_ids": weights, "live_trip_ids": live}


def purge_raw_points(session: Session, *, older_than: timedelta) -> dict[str, int]:
    """Drop the raw GPS points of trips that ended more than ``older_than`` ago: the live points of ended
    live trips, and the stored points of trips (their matched segment paths, which training uses, stay)."""
    cutoff = utc_now() - older_than
    ended = select(LiveTrip.id).where(LiveTrip.status == "ended", LiveTrip.ended_at < cutoff)
    live = session.execute(delete(LivePoint).where(LivePoint.trip_id.in_(ended)))
    holding = func.json_array_length(Trip.points) > 0  # an hourly purge leaves the emptied ones alone
    stored = session.execute(update(Trip).where(Trip.created_at < cutoff, holding).values(points=[]))
    session.flush()
    return {"live_points": int(live.rowcount or 0), "trips": int(stored.rowcount or 0)}  # type: ignore[attr-defined]


# -- learned travel times -------------------------------------------------------------------------------------
def stored_traces(session: Session, *, network_id: int) -> list[tuple[int, list[list[float]]]]:
    """(trip id, raw points) of every stored trip on the network that still has its points, oldest first."""
    query = (
        select(Trip.id, Trip.points)
        .where(Trip.network_id == network_id)
        .order_by(Trip.started_at.is_(None), Trip.started_at, Trip.id)
    )
    return [(trip_id, points) for trip_id, points in session.execute(query) if points]


def store_travel_times(
    session: Session,
    *,
    network_id: int,
    timezone: str,
    hour_edges: Sequence[int],
    model: bytes,
    metrics: dict[str, Any],
) -> TravelTimesRow:
    """Insert a travel-time model and make it the network's active one (in the caller's transaction)."""
    session.execute(update(TravelTimesRow).where(TravelTimesRow.network_id == network_id).values(active=False))
    row = TravelTimesRow(
        network_id=network_id, timezone=timezone, hour_edges=list(hour_edges), model=model, metrics=metrics, active=True
    )
    session.add(row)
    session.flush()
    return row


_ACTIVE_TRAVEL_TIMES = select(TravelTimesRow.id).where(
    TravelTimesRow.network_id == bindparam("network_id"), TravelTimesRow.active.is_(True)
)


def active_travel_times_id(session: Session, *, network_id: int) -> int | None:
    """The id of the network's active travel-time model, or None (durations from posted speeds)."""
    return session.execute(_ACTIVE_TRAVEL_TIMES, {"network_id": network_id}).scalar()


def list_travel_times(session: Session, *, network_id: int) -> list[TravelTimesRow]:
    return list(
        session.scalars(
            select(TravelTimesRow).where(TravelTimesRow.network_id == network_id).order_by(TravelTimesRow.id.desc())
        )
    )


# -- incidents ------------------------------------------------------------------------------------------------
def add_incident(
    session: Session,
    *,
    network_id: int,
    kind: str,
    factor: float,
    segments: Sequence[int],
    starts_at: datetime,
    ends_at: datetime,
    description: str = "",
) -> Incident:
    row = Incident(
        network_id=network_id,
        kind=kind,
        factor=factor,
        segments=[int(s) for s in segments],
        starts_at=starts_at,
        ends_at=ends_at,
        description=description,
    )
    session.add(row)
    session.flush()
    return row


_OPEN_INCIDENTS = (
    select(Incident.id, Incident.starts_at, Incident.ends_at)
    .where(Incident.network_id == bindparam("network_id"), Incident.ends_at > bindparam("at"))
    .order_by(Incident.id)
)


def open_incidents(session: Session, *, network_id: int, at: datetime) -> list[tuple[int, datetime, datetime]]:
    """(id, starts_at, ends_at) of the network's incidents not yet ended at ``at`` (in force or still to
    come), oldest first: serving keeps them until one of them changes and picks those in force by time."""
    rows = session.execute(_OPEN_INCIDENTS, {"network_id": network_id, "at": at}).all()
    return [(int(i), starts, ends) for i, starts, ends in rows]


def incidents_by_id(session: Session, *, ids: Sequence[int]) -> list[Incident]:
    return list(session.scalars(select(Incident).where(Incident.id.in_(list(ids))).order_by(Incident.id)))


def list_incidents(
    session: Session, *, network_id: int | None = None, at: datetime | None = None, limit: int = 100, offset: int = 0
) -> list[Incident]:
    """Incidents, newest first; with ``at``, only those not yet ended then."""
    query = select(Incident).order_by(Incident.id.desc()).limit(limit).offset(offset)
    if network_id is not None:
        query = query.where(Incident.network_id == network_id)
    if at is not None:
        query = query.where(Incident.ends_at > at)
    return list(session.scalars(query))
