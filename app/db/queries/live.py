"""Live trips and their points."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import bindparam, func, select, true
from sqlalchemy.orm import Session

from app.db import generation
from app.db.base import utc_now
from app.db.queries.common import NotFoundError
from app.db.queries.users import ensure_user
from app.db.tables import (
    LivePoint,
    LiveTrip,
    ServingGeneration,
    User,
)
from models.errors import ProcabError


def create_live_trip(session: Session, *, trip_id: str, network_id: int, user: str) -> LiveTrip:
    row = LiveTrip(id=trip_id, network_id=network_id, user_id=ensure_user(session, external_id=user).id)
    session.add(row)
    session.flush()
    return row


def end_live_trip(session: Session, *, trip_id: str, stored_trip_id: int | None) -> None:
    """Mark a live trip ended, pointing at the trip stored from it (if any)."""
    row = session.get(LiveTrip, trip_id)
    if row is None:
        raise NotFoundError(f"trip {trip_id} does not exist")
    row.status, row.ended_at, row.trip_id = "ended", utc_now(), stored_trip_id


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
