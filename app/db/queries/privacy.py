"""Deleting a user and purging raw points."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session

from app.db.base import utc_now
from app.db.queries.common import NotFoundError
from app.db.tables import (
    ActiveWeights,
    ApiKey,
    LivePoint,
    LiveTrip,
    Network,
    Trip,
    User,
    Weights,
)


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
