"""Learned travel-time models."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import bindparam, select, update
from sqlalchemy.orm import Session

from app.db.tables import (
    TravelTimesRow,
    Trip,
)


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
