"""Stored trips: adding, listing, the training set, and the keys of their ends (the destination prior's cache)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import bindparam, func, select
from sqlalchemy.orm import Session

from app.db.queries.common import NotFoundError
from app.db.queries.users import ensure_user
from app.db.tables import (
    Network,
    Trip,
    User,
)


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


@dataclass(frozen=True)
class WholeTripEnds:
    """``whole_trip_ends``' answer."""

    stored: int  # whole trips of the network (of the user) stored now
    read: int  # of them, those with an id above ``after``
    ends: NDArray[np.int64]  # (n, 2) their first and last segments, in id order (empty paths left out)


def whole_trip_ends(
    session: Session, *, network_id: int, user_id: int | None = None, after: int = 0, upto: int
) -> WholeTripEnds:
    """The ends of the whole trips of a network (of one user when ``user_id``) with ``after`` < id ≤ ``upto``,
    and how many with id ≤ ``upto`` are stored: a caller holding the ends up to ``after`` has them all when
    ``stored`` is what it held plus ``read`` (a trip given a lower id can commit later, on PostgreSQL)."""
    where = [_TRIPS.c.network_id == network_id, _TRIPS.c.kind == "trip", _TRIPS.c.id <= upto]
    if user_id is not None:
        where.append(_TRIPS.c.user_id == user_id)
    stored = int(session.execute(select(func.count()).select_from(_TRIPS).where(*where)).scalar_one())
    query = select(_TRIPS.c.segment_path).where(*where, _TRIPS.c.id > after).order_by(_TRIPS.c.id)
    paths = list(session.scalars(query))
    pairs = [(path[0], path[-1]) for path in paths if path]
    return WholeTripEnds(stored, len(paths), np.array(pairs, dtype=np.int64).reshape(-1, 2))
