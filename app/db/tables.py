"""The tables. Weights rows never change: a training inserts new rows, and ``active_weights`` says which row
serves each (network, scope, key) — flipped for a whole training run in one transaction, so caches keyed
by a weights id never need invalidating."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy.orm import Mapped, mapped_column

from app.db.base import Base, UTCDateTime, utc_now

# "type": latent driver types; "attribute": drivers described by their attributes
SCOPES = ("population", "group", "user", "type", "attribute")
JOB_STATUSES = ("queued", "running", "succeeded", "failed")
ROLES = ("admin", "client")
#: jobs in these states hold their scope: a second job on the same (network, scope) is refused
ACTIVE_JOB_STATUSES = ("queued", "running")


class Network(Base):
    __tablename__ = "networks"
    __table_args__ = (UniqueConstraint("name", "version"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    version: Mapped[str] = mapped_column(String(64))  # the RoadNetwork content hash
    artifact: Mapped[str] = mapped_column(String(500))  # path of the .npz, relative to the data directory
    feature_set_version: Mapped[int] = mapped_column(Integer)
    feature_names: Mapped[list[str]] = mapped_column(JSON)
    n_segments: Mapped[int] = mapped_column(Integer)
    n_turns: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    #: raised when stored trips are deleted: with the newest trip id, what cached trip-end priors are keyed by
    trips_removed: Mapped[int] = mapped_column(Integer, default=0, server_default="0")


class User(Base):
    __tablename__ = "users"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    external_id: Mapped[str] = mapped_column(String(200), unique=True)
    group_key: Mapped[str] = mapped_column(String(200), default="default", index=True)
    attributes: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)


class Trip(Base):
    __tablename__ = "trips"
    __table_args__ = (
        UniqueConstraint("network_id", "user_id", "external_id"),
        Index("ix_trips_network_id_started_at", "network_id", "started_at"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    network_id: Mapped[int] = mapped_column(ForeignKey("networks.id", ondelete="CASCADE"))
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    external_id: Mapped[str] = mapped_column(String(200))
    source: Mapped[str] = mapped_column(String(50))  # porto, gpx, csv, geojson, simulated, live
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    points: Mapped[list[list[float]]] = mapped_column(JSON)  # [[lon, lat, t], …]; t null when untimed
    segment_path: Mapped[list[int]] = mapped_column(JSON)  # the longest matched piece
    matched_share: Mapped[float] = mapped_column(Float)
    breaks: Mapped[int] = mapped_column(Integer, default=0)
    #: "trip" (its ends are an origin and a destination) or "piece" (seen between entering and leaving the map:
    #: it teaches route choice only)
    kind: Mapped[str] = mapped_column(String(10), default="trip", server_default="trip")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)


class TrainingJob(Base):
    __tablename__ = "training_jobs"
    __table_args__ = (
        CheckConstraint(f"status IN {JOB_STATUSES!r}", name="status"),
        # The scope lock: at most one queued or running job per (network, scope), on both backends.
        Index(
            "uq_training_jobs_active_scope",
            "network_id",
            "scope",
            unique=True,
            sqlite_where=text(f"status IN {ACTIVE_JOB_STATUSES!r}"),
            postgresql_where=text(f"status IN {ACTIVE_JOB_STATUSES!r}"),
        ),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    network_id: Mapped[int] = mapped_column(ForeignKey("networks.id", ondelete="CASCADE"), index=True)
    scope: Mapped[str] = mapped_column(String(220))  # "all", "group:KEY" or "user:ID"
    status: Mapped[str] = mapped_column(String(20), default="queued", index=True)
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    stage: Mapped[str] = mapped_column(String(200), default="queued")
    parameters: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class Weights(Base):
    __tablename__ = "weights"
    __table_args__ = (
        CheckConstraint(f"scope IN {SCOPES!r}", name="scope"),
        Index("ix_weights_network_id_scope_scope_key", "network_id", "scope", "scope_key"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    network_id: Mapped[int] = mapped_column(ForeignKey("networks.id", ondelete="CASCADE"))
    scope: Mapped[str] = mapped_column(String(20))
    scope_key: Mapped[str] = mapped_column(String(200))  # "" for the population
    feature_set_version: Mapped[int] = mapped_column(Integer)
    feature_names: Mapped[list[str]] = mapped_column(JSON)
    theta: Mapped[list[float]] = mapped_column(JSON)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    job_id: Mapped[int | None] = mapped_column(ForeignKey("training_jobs.id", ondelete="SET NULL"), nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    #: per-segment residual rewards (float64 bytes, one per segment), on the population row of a run
    segment_rewards: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    #: the row whose residuals this row's θ was fitted on top of (None: itself, or none)
    residuals_from: Mapped[int | None] = mapped_column(ForeignKey("weights.id", ondelete="SET NULL"), nullable=True)


class ActiveWeights(Base):
    """Which weights row serves each (network, scope, key)."""

    __tablename__ = "active_weights"

    network_id: Mapped[int] = mapped_column(ForeignKey("networks.id", ondelete="CASCADE"), primary_key=True)
    scope: Mapped[str] = mapped_column(String(20), primary_key=True)
    scope_key: Mapped[str] = mapped_column(String(200), primary_key=True)
    weights_id: Mapped[int] = mapped_column(ForeignKey("weights.id", ondelete="CASCADE"))
    activated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)


class ApiKey(Base):
    """An API key, stored only as its SHA-256 digest (keys are 256-bit random, so no salt is needed)."""

    __tablename__ = "api_keys"
    __table_args__ = (CheckConstraint(f"role IN {ROLES!r}", name="role"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    digest: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(16))  # the key's first characters, to recognise it in lists
    role: Mapped[str] = mapped_column(String(20))
    user_id: Mapped[int | None] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), nullable=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    revoked_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class LiveTrip(Base):
    """A trip in progress whose GPS points stream in (``POST /v1/trips``); any API process can continue it,
    because its points live here and in-process state is only a cache."""

    __tablename__ = "live_trips"
    __table_args__ = (CheckConstraint("status IN ('active', 'ended')", name="status"),)

    id: Mapped[str] = mapped_column(String(36), primary_key=True)  # a UUID
    network_id: Mapped[int] = mapped_column(ForeignKey("networks.id", ondelete="CASCADE"))
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id", ondelete="CASCADE"), index=True)
    status: Mapped[str] = mapped_column(String(20), default="active")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    #: the stored trip it became when it ended with ``keep``
    trip_id: Mapped[int | None] = mapped_column(ForeignKey("trips.id", ondelete="SET NULL"), nullable=True)


class LivePoint(Base):
    """One GPS point of a live trip; (trip, seq) is the key, so a retried point is stored once."""

    __tablename__ = "live_points"

    trip_id: Mapped[str] = mapped_column(ForeignKey("live_trips.id", ondelete="CASCADE"), primary_key=True)
    seq: Mapped[int] = mapped_column(Integer, primary_key=True)
    lon: Mapped[float] = mapped_column(Float)
    lat: Mapped[float] = mapped_column(Float)
    t: Mapped[float] = mapped_column(Float)
    received_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)


class TravelTimesRow(Base):
    """A learned travel-time model of a network (``models.timing.TravelTimes``), immutable once stored; the
    row with ``active`` serves the network's durations (at most one per network)."""

    __tablename__ = "travel_times"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    network_id: Mapped[int] = mapped_column(ForeignKey("networks.id", ondelete="CASCADE"), index=True)
    timezone: Mapped[str] = mapped_column(String(64))
    hour_edges: Mapped[list[int]] = mapped_column(JSON)
    model: Mapped[bytes] = mapped_column(LargeBinary)  # npz: profile arrays and duration moments
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    active: Mapped[bool] = mapped_column(default=False, server_default=text("false"))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)


class Incident(Base):
    """A closure or slowdown on a network's segments for a time window: served at once (no retraining),
    ignored outside ``[starts_at, ends_at)``."""

    __tablename__ = "incidents"
    # Ids are never reused (SQLite reuses a deleted highest id without this): served caches key by them.
    __table_args__ = ({"sqlite_autoincrement": True},)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    network_id: Mapped[int] = mapped_column(ForeignKey("networks.id", ondelete="CASCADE"), index=True)
    kind: Mapped[str] = mapped_column(String(20))  # closed | slow
    factor: Mapped[float] = mapped_column(Float, default=1.0)  # slow: travel times × factor
    segments: Mapped[list[int]] = mapped_column(JSON)
    starts_at: Mapped[datetime] = mapped_column(UTCDateTime)
    ends_at: Mapped[datetime] = mapped_column(UTCDateTime, index=True)
    description: Mapped[str] = mapped_column(String(500), default="")
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utc_now)


class ServingGeneration(Base):
    """One row: a counter that database triggers raise on every write to the tables a request is resolved
    from (api_keys, users, active_weights, travel_times, incidents, networks; migration 0009). API processes
    cache what they resolve from those tables and check only this counter per request."""

    __tablename__ = "serving_generation"
    __table_args__ = (CheckConstraint("id = 1", name="one_row"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=False)
    value: Mapped[int] = mapped_column(BigInteger)
